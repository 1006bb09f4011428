"""Demonstrations: recording, the on-disk format, loading, window sampling and batches."""

from dwamlib.dataset.collect import CollectConfig, collect, derive_motion, record_episode
from dwamlib.dataset.dataset import BatchConfig, DemoDataset, WindowSampler, make_batch
from dwamlib.dataset.format import Episode, episode_name, load_episode, save_episode, split_of

__all__ = [
    "BatchConfig",
    "CollectConfig",
    "DemoDataset",
    "Episode",
    "WindowSampler",
    "collect",
    "derive_motion",
    "episode_name",
    "load_episode",
    "make_batch",
    "record_episode",
    "save_episode",
    "split_of",
]
