"""The STP (post-)pre-training engine (the names, in one place).

The pieces live in modules with one job each; this module re-exports them so
``from stp_hub.pretrain.engine import ...`` keeps working:

* :mod:`.config`: :class:`TrainConfig`, its checks (errors name fields), architecture specs;
* :mod:`.distributed`: the process group and each process's data share (:class:`PairSampler`);
* :mod:`.run`: the run directory (``log.jsonl``, ``run_config.json``), checkpoints and resuming;
* :mod:`.trainer`: :class:`Trainer` and :func:`train`, the training loop;
* :func:`mask_noise` (per-sample masking noise) is in :mod:`.masking`.
"""

from __future__ import annotations

from .config import (
    ARCH_PRESETS,
    ATTENTION_MODES,
    DATA_KINDS,
    PRECISIONS,
    SAMPLINGS,
    ConfigError,
    TrainConfig,
    resolve_arch,
)
from .distributed import DistInfo, PairSampler, setup_distributed
from .masking import mask_noise
from .run import _STRUCTURAL, _TRAJECTORY, LOG_NAME, RUN_CONFIG_NAME, config_for_resume
from .trainer import Trainer, configure_attention, train

__all__ = [
    "TrainConfig",
    "ConfigError",
    "Trainer",
    "train",
    "resolve_arch",
    "config_for_resume",
    "mask_noise",
    "PairSampler",
    "configure_attention",
    "ATTENTION_MODES",
    "ARCH_PRESETS",
    "PRECISIONS",
    "LOG_NAME",
    "RUN_CONFIG_NAME",
    "SAMPLINGS",
    "DATA_KINDS",
    "DistInfo",
    "setup_distributed",
    "_STRUCTURAL",
    "_TRAJECTORY",
]
