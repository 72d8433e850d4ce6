like: runs/language/vlcm/seed2/checkpoint
data: []
target: td
gamma: 0.99
horizon: 32
ema: 0.99
critic:
  name: mlp
  hidden:
  - 128
  - 128
  activation: tanh
  per_agent_heads: false
  orthogonal_init: true
  lr: 0.0005
  inputs: observations
  obs_width: 96
  families:
  - rware
  - offroad
  time_left: true
  constraints: []
  checkpoint: null
  frozen: false
constraint_code: true
steps: 750
batch_size: 256
lr: 0.001
seed: 2
threads: null
overwrite: false
run_dir: runs/language/mlp-code/seed2
