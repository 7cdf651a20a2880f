# @package _global_
# Stand-in of FastWAM's configs/train.yaml (tests only), the keys the LIBERO eval reads.

defaults:
  - _self_
  - data: null
  - model: null
  - task: null

eval_num_inference_steps: 10
mixed_precision: "bf16"
seed: 42
