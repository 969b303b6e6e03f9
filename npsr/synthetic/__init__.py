"""Synthetic data: procedural shapes and worlds, virtual scanners, surface samples, corruptions and ground-truth occupancy."""
