"""The dataset layer: the episode shard format and its reader and writer (:mod:`marl_vlcm.data.episodes`:
numpy, PIL and webdataset only) and the clip loader with its TD and Monte-Carlo targets
(:mod:`marl_vlcm.data.clips`: torch), and how a dataset folder lies on disk, with the check that a split's
worlds are all there and finished (:mod:`marl_vlcm.data.layout`: standard library). ``collect`` writes the
shards, ``check-data`` verifies them, and both critics' pretraining and ``evaluate-critic`` read them; nothing
here knows a critic."""

from marl_vlcm.data.clips import (
    ClipConfig,
    ClipDataset,
    FrameError,
    action_features,
    anchors,
    clip_loader,
    collate_clips,
    dataset_dirs,
    discounted_returns,
    episode_clips,
    episode_layout,
    resize_frames,
    shard_urls,
    split_shards,
    window,
)
from marl_vlcm.data.episodes import (
    ACTION_KINDS,
    ARRAY_KEYS,
    SCHEMA_VERSION,
    DataError,
    Episode,
    ShardCheck,
    check_episode,
    decode_episode,
    decode_png,
    encode_episode,
    encode_png,
    read_samples,
    sample_digest,
    sha256,
    verify_shard,
    write_shard,
)

__all__ = ["ACTION_KINDS", "ARRAY_KEYS", "SCHEMA_VERSION", "ClipConfig", "ClipDataset", "DataError", "Episode",
           "FrameError", "ShardCheck", "action_features", "anchors", "check_episode", "clip_loader", "collate_clips",
           "dataset_dirs", "decode_episode", "decode_png", "discounted_returns", "encode_episode", "encode_png",
           "episode_clips", "episode_layout", "read_samples", "resize_frames", "sample_digest", "sha256",
           "shard_urls", "split_shards", "verify_shard", "window", "write_shard"]
