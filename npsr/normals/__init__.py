"""Normals: estimation for unoriented clouds (PCA, a learned estimator) and orientation (signs, views, inverted bodies)."""
