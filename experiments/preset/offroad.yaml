# @package _global_
# MAPPO preset for offroad-3ag with the learned MLP critic.
# Training episodes use the world's default max_steps=400, so the in-training deterministic eval runs at
# the same episode settings as the expert; each of the 128 envs steps 150 frames per batch (all envs are
# reset at every batch, a cut episode is bootstrapped by the critic).
env:
  num_envs: 128
frames_per_batch: 19200
total_frames: 960000
algorithm:
  gamma: 0.99
  lmbda: 0.95
  entropy_coef: 0.001
  epochs: 4
  minibatches: 8
actor:
  hidden: [128, 128]
  lr: 5.0e-4
critic:
  hidden: [128, 128]
  lr: 5.0e-4
eval:
  every_frames: 96000
  episodes: 16
  video: false
logger:
  wandb: false
