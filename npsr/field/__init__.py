"""The field: the grid and box convention, merging, denoising, tangent discs, the rasteriser and the classical Poisson solver (DPSR)."""
