defaults:
- pretrain
- override critic: vlcm
- _self_
model:
  backbone: tiny-4tok
  backbone_revision: null
  adapters: lora
  mode: null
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
  vision: efficientnet-lite0
  vision_resolution: 32
  vision_cut: stage5
  vision_tokens: 4
  text: minilm
  film: true
  film_obs: true
data:
  train:
  - /work/main/runs/language/data/train
  calibration:
  - /work/main/runs/language/data/calib
  clip:
    horizon: 32
    convention: causal
    gamma: 0.99
    bootstrap_horizon: null
    clips_per_episode: 32
    stride: 32
    family_weights: {}
    resolution: null
    frames: true
    bootstrap: false
    actions: previous
    constant_prompt: null
    relabel: true
    relabel_exclude:
    - keep_out_west
    shuffle_buffer: 256
    seed: 1
    on_error: raise
  workers: 1
  streams: null
logger:
  wandb: false
  wandb_mode: offline
  project: marl-vlcm
target: mc
ema: 0.99
con_weight: 0.1
rank_margin: 0.05
latent_margin: 0.5
step_loss_weight: 0.5
interval_weight: 0.5
coverage: 0.9
calibration_clips_per_episode: 8
lr: 0.001
weight_decay: 0.01
warmup_steps: 20
min_lr_ratio: 0.1
max_grad_norm: 1.0
batch_size: 32
micro_batch: 8
steps: 2400
checkpoint_every: 600
stats_clips: 512
time_limit_s: null
seed: 1
device: cpu
threads: null
resume: false
overwrite: false
run_dir: /work/main/runs/language/parts-film-obs-relabel/seed1
