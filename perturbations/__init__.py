"""Perturbation transforms, one module per dimension, registered by name."""

from bench.registry import Registry

PERTURBATIONS = Registry("perturbation")
DIMENSIONS = ("camera", "robot", "language", "light", "background", "noise", "layout")
for _dim in DIMENSIONS:
    PERTURBATIONS.register(_dim, f"perturbations.{_dim}:{_dim.capitalize()}Perturbation")
