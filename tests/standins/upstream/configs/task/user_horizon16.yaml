# @package _global_
# A user's own task (tests only): the released joint task trained on 17-frame clips, so a 16-step
# chunk (upstream: EVALUATION.action_horizon null -> data.train.num_frames - 1). sim_libero.yaml's
# own EVALUATION block comes after the task in its defaults, so a task cannot change it.

defaults:
  - libero_joint_2cam224_1e-4
  - _self_

data:
  train:
    num_frames: 17
