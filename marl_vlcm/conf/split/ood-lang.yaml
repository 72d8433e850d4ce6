# @package _global_
# Out-of-distribution worlds of the language study: the unseen terrain 7 with every constraint variant
# (none included), planner hint off, obeying and blind expert levels. `marl-vlcm collect split=ood-lang
# seed=2`; its test set is split=ood-lang-test.
worlds:
  - {env: offroad-3ag, name: offroad-3ag-t7, overrides: {terrain_seed: 7, constraint: none, planner_hint: false}}
  - {env: offroad-3ag, name: offroad-3ag-t7-avoid-rough, overrides: {terrain_seed: 7, constraint: avoid_rough, planner_hint: false}}
  - {env: offroad-3ag, name: offroad-3ag-t7-keep-out-north, overrides: {terrain_seed: 7, constraint: keep_out_north, planner_hint: false}}
  - {env: offroad-3ag, name: offroad-3ag-t7-keep-out-south, overrides: {terrain_seed: 7, constraint: keep_out_south, planner_hint: false}}
  - {env: offroad-3ag, name: offroad-3ag-t7-keep-out-east, overrides: {terrain_seed: 7, constraint: keep_out_east, planner_hint: false}}
  - {env: offroad-3ag, name: offroad-3ag-t7-keep-out-west, overrides: {terrain_seed: 7, constraint: keep_out_west, planner_hint: false}}
  - {env: offroad-3ag, name: offroad-3ag-t7-stay-close, overrides: {terrain_seed: 7, constraint: stay_close, planner_hint: false}}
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
out_dir: runs/data/ood-lang-seed${seed}
