# @package _global_
# In-distribution worlds of the language study: Offroad terrains 0 and 1, each with no constraint and with
# every constraint variant but the held-out one (keep_out_west, the heldout-lang split), planner hint off, so
# the constraint is stated only in the prompt. Every expert level comes twice, obeying the constraint and
# blind to it, so the same states carry different returns under the different prompts. The shards store
# each step's reward decomposed by constraint (counterfactual returns). `marl-vlcm collect split=id-lang
# seed=0`; its test set is split=id-lang-test seed=1.
worlds:
  - {env: offroad-3ag, name: offroad-3ag-t0, overrides: {terrain_seed: 0, constraint: none, planner_hint: false}}
  - {env: offroad-3ag, name: offroad-3ag-t0-avoid-rough, overrides: {terrain_seed: 0, constraint: avoid_rough, planner_hint: false}}
  - {env: offroad-3ag, name: offroad-3ag-t0-keep-out-north, overrides: {terrain_seed: 0, constraint: keep_out_north, planner_hint: false}}
  - {env: offroad-3ag, name: offroad-3ag-t0-keep-out-south, overrides: {terrain_seed: 0, constraint: keep_out_south, planner_hint: false}}
  - {env: offroad-3ag, name: offroad-3ag-t0-keep-out-east, overrides: {terrain_seed: 0, constraint: keep_out_east, planner_hint: false}}
  - {env: offroad-3ag, name: offroad-3ag-t0-stay-close, overrides: {terrain_seed: 0, constraint: stay_close, planner_hint: false}}
  - {env: offroad-3ag, name: offroad-3ag-t1, overrides: {terrain_seed: 1, constraint: none, planner_hint: false}}
  - {env: offroad-3ag, name: offroad-3ag-t1-avoid-rough, overrides: {terrain_seed: 1, constraint: avoid_rough, planner_hint: false}}
  - {env: offroad-3ag, name: offroad-3ag-t1-keep-out-north, overrides: {terrain_seed: 1, constraint: keep_out_north, planner_hint: false}}
  - {env: offroad-3ag, name: offroad-3ag-t1-keep-out-south, overrides: {terrain_seed: 1, constraint: keep_out_south, planner_hint: false}}
  - {env: offroad-3ag, name: offroad-3ag-t1-keep-out-east, overrides: {terrain_seed: 1, constraint: keep_out_east, planner_hint: false}}
  - {env: offroad-3ag, name: offroad-3ag-t1-stay-close, overrides: {terrain_seed: 1, constraint: stay_close, planner_hint: false}}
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
out_dir: runs/data/id-lang-seed${seed}
