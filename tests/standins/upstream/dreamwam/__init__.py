"""Stand-in for hustvl/DreamWAM's ``dreamwam`` package (tests only)."""

CALLS: list = []
