"""Training: the object model, the scene model's windows, the learned normal estimator and the ablations."""
