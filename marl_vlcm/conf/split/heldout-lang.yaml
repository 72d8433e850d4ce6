# @package _global_
# The held-out constraint variant of the language study: keep_out_west, a keep-out phrasing never trained on
# (id-lang has the northern, southern and eastern halves), on the training terrains 0 and 1, planner hint
# off, obeying and blind expert levels. `marl-vlcm collect split=heldout-lang seed=2`; its test set is
# split=heldout-lang-test.
worlds:
  - {env: offroad-3ag, name: offroad-3ag-t0-keep-out-west, overrides: {terrain_seed: 0, constraint: keep_out_west, planner_hint: false}}
  - {env: offroad-3ag, name: offroad-3ag-t1-keep-out-west, overrides: {terrain_seed: 1, constraint: keep_out_west, planner_hint: false}}
levels:
  - {name: random, kind: random}
  - {name: epsilon-0.7, epsilon: 0.7}
  - {name: epsilon-0.7-blind, epsilon: 0.7, obey_constraint: false}
  - {name: miss-goal-0.5, miss_goal_prob: 0.5}
  - {name: miss-goal-0.5-blind, miss_goal_prob: 0.5, obey_constraint: false}
  - {name: epsilon-0.3, epsilon: 0.3}
  - {name: epsilon-0.3-blind, epsilon: 0.3, obey_constraint: false}
  - {name: expert}
  - {name: expert-blind, obey_constraint: false}
out_dir: runs/data/heldout-lang-seed${seed}
