"""All file formats in one place: oriented clouds in, meshes out (atomically).

Clouds: PLY (vertex x y z with nx ny nz or normal_x normal_y normal_z), OBJ (v, with vn),
text clouds (XYZ, XYZN, XYZRGB, PTS, TXT, CSV, ASC: ``text``), NPY ((N, 6) or (N, 3) array), NPZ
(arrays ``points``, ``normals`` and optionally ``viewpoints``), meshes (PLY, OBJ, OFF,
STL, GLB/GLTF with faces: sampled by area, with face normals), and scans: PCD (ascii, binary,
binary_compressed; its VIEWPOINT is the sensor position), KITTI Velodyne .bin (float32 x y z
intensity; the sensor at the origin) and LAS / LAZ (through laspy, the ``npsr[las]`` extra).
Meshes out: PLY, OBJ, STL, OFF, GLB, chosen by the output's extension.
Voxel grids (training and evaluation ground truth): binvox, ModelNet .mat (key
``instance``), .npz / .npy grids ((r, r, r) or a stack (K, r, r, r)).

Modules: ``clouds`` (the cloud readers), ``text`` (text clouds), ``pcd`` (PCD with LZF), ``meshes`` (mesh reading and
writing), ``headers`` (every header's counts held against the file's size before it is read), ``voxels``,
``atomic`` (atomic writes) and ``base`` (what they share); this package re-exports their public names.
"""
from __future__ import annotations

from npsr.common.atomic import TMP_TAG, check_folder, check_writable, hold_folder, temp_name_glob, write_atomic
from npsr.io.base import CloudFile
from npsr.io.clouds import (CLOUD_FORMATS, LAS_SENSOR, NORMAL_NAMES, NPZ_ARRAYS, check_input, cloud_of, mesh_cloud, read_cloud,
                     read_cloud_file, transfer_colors, write_las)
from npsr.io.meshes import (FLOAT32_FORMATS, FLOAT32_TOLERANCE, MESH_FORMATS, check_float32_room, check_output, mesh_bytes,
                     read_mesh, to_open3d, write_cloud_ply, write_mesh)
from npsr.io.pcd import LZF_MAX_RATIO
from npsr.io.voxels import VOXEL_FORMATS, read_voxels

__all__ = ["CLOUD_FORMATS", "MESH_FORMATS", "VOXEL_FORMATS", "NORMAL_NAMES", "NPZ_ARRAYS", "LZF_MAX_RATIO",
           "FLOAT32_FORMATS", "FLOAT32_TOLERANCE", "TMP_TAG", "CloudFile", "read_cloud", "read_cloud_file", "cloud_of",
           "mesh_cloud", "transfer_colors", "read_mesh", "mesh_bytes", "write_mesh", "write_cloud_ply", "write_las", "LAS_SENSOR", "to_open3d",
           "check_float32_room", "check_input", "check_output", "check_folder", "check_writable", "hold_folder",
           "temp_name_glob", "write_atomic", "read_voxels"]
