# @package _global_
# The test set of ood-lang: the same worlds, 100 episodes each (round robin over the levels), as id-test /
# ood-test are for id / ood. `marl-vlcm collect split=ood-lang-test seed=2` (a seed
# disjoint from the training data's).
defaults:
  - ood-lang
  - _self_
episodes: 100
out_dir: runs/data/ood-lang-test-seed${seed}
