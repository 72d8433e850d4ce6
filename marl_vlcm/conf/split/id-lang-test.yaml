# @package _global_
# The test set of id-lang: the same worlds, 100 episodes each (round robin over the levels), as id-test /
# ood-test are for id / ood. `marl-vlcm collect split=id-lang-test seed=1` (a seed
# disjoint from the training data's).
defaults:
  - id-lang
  - _self_
episodes: 100
out_dir: runs/data/id-lang-test-seed${seed}
