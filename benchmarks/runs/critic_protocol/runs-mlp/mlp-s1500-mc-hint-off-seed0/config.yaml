like: null
data:
- /work/main/runs/critic_protocol/data/hint-on/train/rware-tiny-2ag
- /work/main/runs/critic_protocol/data/hint-on/train/rware-small-4ag
- /work/main/runs/critic_protocol/data/hint-off/train/offroad-3ag-t0
- /work/main/runs/critic_protocol/data/hint-off/train/offroad-3ag-t1
target: mc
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
constraint_code: false
steps: 1500
batch_size: 256
lr: 0.001
seed: 0
threads: 1
overwrite: false
run_dir: /work/main/runs/critic_protocol/runs-mlp/mlp-s1500-mc-hint-off-seed0
