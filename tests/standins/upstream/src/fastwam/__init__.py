"""Stand-in for yuantianyuan01/FastWAM's ``fastwam`` package (tests only). It sits under
``src/`` as upstream's does, so the adapter finds the stand-in ``configs/`` two levels up, and
composes them with the real hydra; ``runtime`` builds a tiny model with upstream's call shape."""

CALLS: list = []
