# @package _global_
# The test set of heldout-lang: the same worlds, 100 episodes each (round robin over the levels), as id-test /
# ood-test are for id / ood. `marl-vlcm collect split=heldout-lang-test seed=2` (a seed
# disjoint from the training data's).
defaults:
  - heldout-lang
  - _self_
episodes: 100
out_dir: runs/data/heldout-lang-test-seed${seed}
