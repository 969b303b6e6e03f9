"""Meshing: the occupancy level and marching cubes, vertex refinement onto the points' tangent planes, and trimming."""
