"""Demonstration datasets and action-chunk sampling on TorchRL replay buffers.

- :mod:`~edar_rl.data.format`: the dataset directory every source writes (memory-mapped frames +
  ``meta.json``) and :class:`EdarDataset` to open it;
- :mod:`~edar_rl.data.chunks`: :class:`ChunkDataset`, the seedable ``(X_t, A_t, X_{t+H})`` sampler;
- :mod:`~edar_rl.data.training_batches`: the batches of training under a
  :class:`~edar_rl.context.ContextSpec` (``make_chunk_dataset``, ``sample_batch``, ``TargetBuilder``;
  not re-exported here, so that ``edar_rl.data`` stays free of the image encoders);
- :class:`NormalizationStats` (defined in :mod:`edar_rl.normalization`, re-exported here): the
  one place actions and states are normalised;
- sources: :func:`collect_metaworld_demos` and :func:`collect_libero_demos` (scripted experts),
  :func:`convert_lerobot` (LeRobot v2.1 / v3.0 directories), :func:`convert_calvin` (CALVIN splits),
  :func:`convert_libero_hdf5` (LIBERO's original ``*_demo.hdf5`` files), :func:`write_synthetic_dataset`
  (tests, toy configs); :mod:`~edar_rl.data.convert` detects and converts an external folder in one call
  (:mod:`~edar_rl.data.detect` says which format it holds);
- :class:`TeleopNoise` (:mod:`~edar_rl.data.demo_noise`): teleoperation-style perturbations of a
  scripted expert (correlated drift, pauses, corrective detours), for "noisy demonstrations";
- ``python -m edar_rl.data.summary DIR``: a readable summary.
"""

from __future__ import annotations

from edar_rl.data.calvin import CalvinReader, convert_calvin, load_calvin_language_annotations
from edar_rl.data.chunks import ChunkDataset, ContextSource
from edar_rl.data.demo_noise import TeleopNoise
from edar_rl.data.format import (
    DatasetMeta,
    DatasetWriter,
    EdarDataset,
    EpisodeInfo,
    load_dataset,
    merge_datasets,
)
from edar_rl.data.lerobot import LeRobotLocalReader, convert_lerobot
from edar_rl.data.libero import LiberoHDF5Reader, convert_libero_hdf5
from edar_rl.normalization import FeatureStats, NormalizationMode, NormalizationStats
from edar_rl.data.synthetic import write_synthetic_dataset

__all__ = [
    "CalvinReader",
    "ChunkDataset",
    "CollectConfig",
    "ContextSource",
    "DatasetMeta",
    "DatasetWriter",
    "EdarDataset",
    "EpisodeInfo",
    "FeatureStats",
    "LeRobotLocalReader",
    "LiberoHDF5Reader",
    "NormalizationMode",
    "NormalizationStats",
    "TeleopNoise",
    "collect_libero_demos",
    "collect_metaworld_demos",
    "convert_calvin",
    "convert_lerobot",
    "convert_libero_hdf5",
    "load_calvin_language_annotations",
    "load_dataset",
    "merge_datasets",
    "summarize",
    "write_synthetic_dataset",
]


def __getattr__(name: str):
    # collect and summary are also `python -m` entry points: importing them here eagerly would
    # make runpy warn that the module was imported before being run.
    if name in ("CollectConfig", "collect_metaworld_demos"):
        from edar_rl.data import collect

        return getattr(collect, name)
    if name == "collect_libero_demos":
        from edar_rl.data.collect_libero import collect_libero_demos

        return collect_libero_demos
    if name == "summarize":
        from edar_rl.data import summary

        return summary.summarize
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
