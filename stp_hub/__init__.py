"""stp_hub: frozen STP encoders for robot learning.

>>> from stp_hub import load_stp
>>> enc = load_stp("vit-b16")          # frozen, eval mode, published weights
>>> feats = enc.extract(images)        # (N, 768) float32 [CLS] features

Importing the package is cheap: no hub access, no model building. Heavy modules are
imported on first use of the names below.
"""

from __future__ import annotations

import importlib
from typing import Any

from .errors import (CheckpointError, DownloadVerificationError, NoPretrainedWeightsError, STPHubError,
                     UnknownModelError, WeightsUnavailableError)
from .registry import get_variant, list_models, register_variant

__version__ = "0.1.0"

_LAZY = {
    "load_stp": "stp_hub.loader",
    "save_pretrained": "stp_hub.loader",
    "convert": "stp_hub.loader",
    "STPEncoder": "stp_hub.encoder",
    "build_encoder": "stp_hub.encoder",
    "Preprocessor": "stp_hub.transforms",
    "preprocess": "stp_hub.transforms",
}

__all__ = [
    "load_stp", "save_pretrained", "convert", "list_models", "get_variant", "register_variant",
    "STPEncoder", "build_encoder", "Preprocessor", "preprocess",
    "STPHubError", "UnknownModelError", "NoPretrainedWeightsError", "CheckpointError",
    "WeightsUnavailableError", "DownloadVerificationError", "__version__",
]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'stp_hub' has no attribute {name!r}")


def __dir__() -> list:
    return sorted(set(globals()) | set(_LAZY))
