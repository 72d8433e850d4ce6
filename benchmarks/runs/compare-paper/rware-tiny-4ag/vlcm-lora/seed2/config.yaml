env:
  name: rware-tiny-4ag
  num_envs: 32
  max_steps: null
  team_reward: true
  backend: batched
  planner_hint: null
  overrides: {}
critic:
  name: vlcm
  checkpoint: runs/critic_protocol/runs-causal/tiny4tok-s2400-mc-hint-off-seed2/checkpoint
  mode: lora
  lr: 0.0001
  backbone: null
  model:
    backbone: tiny
    backbone_revision: null
    mode: frozen
    lora_rank: 16
    lora_alpha: 32
    lora_dropout: 0.0
    lora_layers: null
    gat_hidden: 256
    gat_layers: 2
    gat_heads: 4
    max_steps: 128
    obs_width: 96
    action_width: 8
    edge_width: 8
    families:
    - rware
    - offroad
    time_left: true
    input_norm: true
    graph: true
    dtype: fp32
    gradient_checkpointing: false
  horizon: 32
  bev_resolution: 64
  window_batch: 16
  lora_layers: 1
  train_graph: null
  layer_cache: true
  frame_batch: 256
  attn_implementation: sdpa
actor:
  hidden:
  - 128
  - 128
  activation: tanh
  share_params: true
  agent_id: true
  orthogonal_init: true
  rnn: true
  lr: 0.0005
algorithm:
  gamma: 0.99
  lmbda: 0.95
  clip_epsilon: 0.2
  entropy_coef: 0.01
  critic_coef: 1.0
  loss_critic_type: smooth_l1
  value_norm: false
  clip_value: false
  epochs: 4
  minibatches: 4
  max_grad_norm: 10.0
  adam_eps: 1.0e-05
  normalize_advantage: true
  chunk_length: 10
collector:
  workers: 1
  threads: 1
  backend: local
  nodes: 1
  cpus_per_node: 1.0
  ray_address: null
logger:
  wandb: false
  wandb_mode: offline
  project: marl-vlcm
eval:
  every_frames: 320000
  episodes: 16
  video: false
  sampled: true
seed: 2
total_frames: 5000000
frames_per_batch: 16000
run_dir: runs/compare-paper/rware-tiny-4ag/vlcm-lora/seed2
device: cpu
threads: 1
precision: auto
checkpoint_every: 10
keep_checkpoints: false
resume: true
overwrite: false
