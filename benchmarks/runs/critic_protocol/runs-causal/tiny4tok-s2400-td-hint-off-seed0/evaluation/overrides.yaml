- checkpoint=/work/main/runs/critic_protocol/runs-causal/tiny4tok-s2400-td-hint-off-seed0/checkpoint
- '+splits={id: [/work/main/runs/critic_protocol/data/hint-on/test-id/rware-tiny-2ag,/work/main/runs/critic_protocol/data/hint-on/test-id/rware-small-4ag,/work/main/runs/critic_protocol/data/hint-off/test-id/offroad-3ag-t0,/work/main/runs/critic_protocol/data/hint-off/test-id/offroad-3ag-t1],
  ood: [/work/main/runs/critic_protocol/data/hint-on/test-ood/rware-tiny-4ag,/work/main/runs/critic_protocol/data/hint-off/test-ood/offroad-3ag-t7,/work/main/runs/critic_protocol/data/hint-off/test-ood/offroad-5ag-t7,/work/main/runs/critic_protocol/data/hint-off/test-ood/offroad-3ag-t7-avoid-rough]}'
- clips=200
- bootstrap_resamples=2000
- adapt_episodes=[0, 1, 2, 5]
- run_dir=/work/main/runs/critic_protocol/runs-causal/tiny4tok-s2400-td-hint-off-seed0/evaluation
