"""LIBERO / LIBERO-Plus benchmark harness.

Importing this package is cheap: it never imports torch, mujoco or LIBERO. Those load inside the
worker that needs them (see ``bench.render`` and ``bench.env``).
"""

# Bump it whenever the same config can give other results: it is in every run's fingerprint, so
# a run dir written by an older harness is refused on resume instead of mixing rows (0.2: layout
# shifts, per-scene noise draws, the WAMs' per-seed noise seed, openpi's default seed 7, and
# observations sampled on upstream's substep, one later than before, per-episode fixture poses,
# NaN actions counted as failures).
__version__ = "0.4.0"
