# @package _global_
# The paper's variant grid (Table II and its box plots) on a GPU with the real backbones' weights:
# `marl-vlcm critic-grid preset=grid-paper train=[DIR] calibration=[DIR] "+splits={id: [DIR], ood: [DIR]}"`.
# Two backbone sizes, frozen and with LoRA, and the no-GAT ablation of the 0.5B LoRA model; frames should be
# collected at the backbones' resolution (384 px).
variants:
  - {name: 0.5b-frozen, overrides: [model.backbone=llava-onevision-0.5b, model.adapters=none]}
  - {name: 0.5b-lora, overrides: [model.backbone=llava-onevision-0.5b, model.adapters=lora]}
  - {name: 7b-frozen, overrides: [model.backbone=llava-next-video-7b, model.adapters=none]}
  - {name: 7b-lora, overrides: [model.backbone=llava-next-video-7b, model.adapters=lora]}
  - {name: 0.5b-lora-no-gat, overrides: [model.backbone=llava-onevision-0.5b, model.adapters=lora, model.graph=false]}
pretrain_overrides: [device=cuda, model.dtype=bf16]
