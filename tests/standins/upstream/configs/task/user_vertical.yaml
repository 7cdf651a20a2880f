# @package _global_
# A user's own task (tests only): cameras stacked vertically, which the adapter does not run.

defaults:
  - libero_uncond_2cam224_1e-4
  - _self_

data:
  train:
    concat_multi_camera: vertical
