"""Perturbation transforms, one module per dimension, registered by name."""

from __future__ import annotations

from bench.core.registry import Registry
from bench.core.errors import BenchError
from bench.core.parsing import Malformed, parse_kv

PERTURBATIONS = Registry("perturbation")
DIMENSIONS = ("camera", "robot", "language", "light", "background", "noise", "layout")
for _dim in DIMENSIONS:
    PERTURBATIONS.register(_dim, f"perturbations.{_dim}:{_dim.capitalize()}Perturbation")


def parse_perturb(text: str) -> tuple[str, dict]:
    name, _, rest = text.partition(":")
    cls = PERTURBATIONS.get(name.strip())
    try:
        params = parse_kv(rest, f"--perturb {name}")
    except Malformed:
        raise BenchError(f"Malformed --perturb {text!r}: expected {name}:key=value[,key=value]; "
                         f"valid keys for {name}: {', '.join(sorted(cls.params_schema))}") from None
    cls(**params)
    return name.strip(), params
