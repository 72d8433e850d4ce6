"""Kept for the readers that import it: the pretrained-critic checkpoint helpers live in
:mod:`marl_vlcm.critics.checkpoint` (an MA-VLCM checkpoint's card, read without building the model, and hub
ids resolved to local folders among them)."""

from marl_vlcm.critics.checkpoint import (  # noqa: F401  (re-exported)
    CONFIG,
    FORMAT,
    FORMAT_VERSION,
    SLOT_INPUTS,
    TRAINING_FIELDS,
    WEIGHT_FILES,
    CheckpointVersionError,
    check_card,
    check_finite_weights,
    check_mappo_checkpoint,
    read_card,
    resolve,
)
