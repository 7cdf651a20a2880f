# @package _global_
# Stand-in of FastWAM's configs/task/libero_uncond_2cam224_1e-4.yaml (tests only).

defaults:
  - override /data: libero_2cam
  - override /model: fastwam
  - _self_

model:
  mot_checkpoint_mixed_attn: false
