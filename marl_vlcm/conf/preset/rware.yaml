# @package _global_
# MAPPO preset for RWARE (`marl-vlcm train env=rware-tiny-2ag preset=rware`), on the batched warehouse
# (env.backend=batched, the default). Starting point: EPyMARL's MAPPO for RWARE (Papoudakis et al. 2021):
# lr 5e-4, entropy bonus 0.01, clip 0.2, gamma 0.99, parameter sharing with agent ids, 4 epochs.
# Choices on top of it, and why:
# - 32 envs x 500 steps = 16,000 frames per iteration (EPyMARL: 10 envs). Every batch starts from reset,
#   so one full 500-step episode per env makes every iteration log finished episodes and no episode is cut;
#   32 worlds cost the batched env little, and more of them lower the gradient variance of a sparse reward.
# - 4 minibatches of 4,000 frames x 4 epochs: 16 gradient steps per iteration, as EPyMARL's 4 epochs.
# - a GRU actor (actor.rnn=true, EPyMARL's RNN agent: Linear 128 + Tanh, GRU 128, linear head), trained on
#   chunks of 10 steps (algorithm.chunk_length): RWARE is partially observable (a 3x3 sensor window), so
#   an agent can act on what it saw before (where it has been, where requested shelves were) rather than on
#   its window alone. The feed-forward actor (actor.rnn=false) levelled off at 28-63% of the scripted
#   expert on rware-tiny-2ag at 20M frames (benchmarks/README.md, "MAPPO learning curves on RWARE").
# - MLP critic [128, 128] Tanh (EPyMARL's hidden size 128) on the global state.
# - agent ids appended to the observations: agents share one network but can specialise.
# - GAE lambda 0.95 and value normalisation (EPyMARL standardises RWARE rewards instead).
# - 20M frames (the learning-curve budget), deterministic evaluation every 63 iterations (1,008,000 frames)
#   on 16 episodes.
env:
  num_envs: 32
frames_per_batch: 16000
total_frames: 20000000
algorithm:
  gamma: 0.99
  lmbda: 0.95
  clip_epsilon: 0.2
  entropy_coef: 0.01
  epochs: 4
  minibatches: 4
actor:
  hidden: [128, 128]
  activation: tanh
  rnn: true
  share_params: true
  agent_id: true
  lr: 5.0e-4
critic:
  hidden: [128, 128]
  lr: 5.0e-4
checkpoint_every: 10
eval:
  every_frames: 1008000
  episodes: 16
  video: false
logger:
  wandb: false
