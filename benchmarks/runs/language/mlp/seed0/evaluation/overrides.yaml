- checkpoint=runs/language/mlp/seed0/checkpoint
- '+splits={id: [runs/language/data/id-test], ood: [runs/language/data/ood-test],
  heldout: [runs/language/data/heldout-test]}'
- prompt_swap=true
- clips=200
- bootstrap_resamples=2000
- run_dir=runs/language/mlp/seed0/evaluation
