"""Evaluation: metrics, classical baselines, the evaluate and bench commands, scene scores and the headless renderer."""
