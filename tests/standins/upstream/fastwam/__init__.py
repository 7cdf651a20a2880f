"""Stand-in for yuantianyuan01/FastWAM's ``fastwam`` package (tests only); it has no configs/,
so the adapter stops at the config check after its package, checkpoint, stats and device checks."""
