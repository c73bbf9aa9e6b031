"""stp_hub: frozen STP encoders for robot learning.

>>> from stp_hub import load_stp
>>> enc = load_stp("vit-b16")          # frozen, eval mode, published weights
>>> feats = enc.extract(images)        # (N, 768) float32 [CLS] features

Importing the package is cheap: no hub access, no model building. Heavy modules are
imported on first use of the names below.
"""

from __future__ import annotations

import importlib.util
import sys
from typing import Any

from ._lazy import lazy_attributes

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


__getattr__, __dir__ = lazy_attributes('stp_hub', _LAZY, globals())


# ---------------------------------------------------------------------------- timm registration
# ``timm.create_model("stp_vit_base_patch16")`` needs our entry points in timm's registry, but
# importing timm costs seconds. So they are registered the moment timm is imported: now, if it
# already is, or else by a one-shot import hook that runs after timm's own module body.
def _register_timm_models() -> None:
    try:
        importlib.import_module("stp_hub.timm_models")
    except Exception as e:  # registration must never break ``import timm``
        import warnings

        warnings.warn(f"stp_hub could not register its models with timm: {e}", RuntimeWarning, stacklevel=2)


class _TimmImportHook:  # a meta path finder (not subclassing importlib.abc: that import costs ~15 ms)
    def find_spec(self, fullname: str, path: Any = None, target: Any = None) -> Any:
        if fullname != "timm":
            return None
        if self in sys.meta_path:
            sys.meta_path.remove(self)  # one-shot, and no recursion into the lookup below
        spec = importlib.util.find_spec("timm")
        if spec is not None and spec.loader is not None:
            spec.loader = _RegisterAfterExec(spec.loader)
        return spec


class _RegisterAfterExec:  # a loader wrapping timm's own
    def __init__(self, inner: Any) -> None:
        self._inner = inner

    def create_module(self, spec: Any) -> Any:
        return self._inner.create_module(spec)

    def exec_module(self, module: Any) -> None:
        module.__loader__ = module.__spec__.loader = self._inner  # timm sees its real loader
        self._inner.exec_module(module)
        _register_timm_models()

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)


if "timm" in sys.modules:
    _register_timm_models()
elif not any(isinstance(f, _TimmImportHook) for f in sys.meta_path):
    sys.meta_path.insert(0, _TimmImportHook())
