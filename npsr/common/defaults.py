"""Defaults that the command line shows without importing the numerical stack."""

MESH_SAMPLES = 50_000  # points drawn by area from a mesh given as input
ORIENT_METHODS = ("views", "propagation")  # orientation of estimated normals without a sensor; the first is the default
NORMAL_ESTIMATORS = ("learned", "pca")  # directions of estimated normals: the first is the default
THRESHOLDS = ("points", "otsu", "iso", "mean")  # where the field is cut (extract.threshold); the first is the default
RESOLUTION = 128  # the grid of one reconstruction
WINDOW, OVERLAP = 96, 32  # voxels per window edge of a scene, and shared by neighbouring windows
SCENE_WINDOW, SCENE_OVERLAP = 64, 16  # ... for the shipped scene model: the windows it was trained on
NORMAL_K = 16  # neighbours of normal estimation
AUTO_TRIM = 3.0  # voxels: the trim of an open cloud's mesh by default, and of a scene without sensors
