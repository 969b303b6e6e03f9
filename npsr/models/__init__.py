"""The learned models: the spectral layer, the Fourier Neural Operator, its input features and the weights files."""
