checkpoint: runs/language/mlp/seed0/checkpoint
splits:
  id:
  - runs/language/data/id-test
  ood:
  - runs/language/data/ood-test
  heldout:
  - runs/language/data/heldout-test
clips: 200
batch_size: 8
seed: 0
backbone: null
bootstrap_resamples: 2000
confidence: 0.95
adapt_episodes:
- 0
- 1
- 2
- 5
adapt_clips_per_episode: 16
prompt_swap: true
run_dir: runs/language/mlp/seed0/evaluation
