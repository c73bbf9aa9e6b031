"""``load_stp``, ``save_pretrained`` and ``convert``: the one-line entry points.

The data flows one way: a source string is resolved to local files (``hub``), read into the
canonical published layout (``checkpoints``), and assigned into a module (``encoder``).
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any, Dict, Optional, Tuple, Union

import torch

from . import hub
from .checkpoints import (Checkpoint, encoder_state_dict, read_checkpoint, safetensors_metadata,
                          save_safetensors_atomic, stp_hub_config, write_stp_hub_dir)
from .encoder import DTypeLike, STPEncoder, build_encoder, resolve_dtype
from .errors import CheckpointError, UnknownModelError
from .registry import (ArchConfig, DataConfig, ModelVariant, get_variant, is_registered, resolve_source,
                       suggest_names, variant_for_arch)

logger = logging.getLogger(__name__)

PathLike = Union[str, "os.PathLike[str]"]
HF_HUB_PREFIX = "hf-hub:"
_PATH_HINTS = (".pth", ".pt", ".bin", ".safetensors", ".ckpt", "/", "\\", "~")


def load_stp(name_or_path: PathLike = "vit-b16", *, pretrained: bool = True,
             device: Union[str, torch.device, None] = None, dtype: DTypeLike = None,
             revision: Optional[str] = None, cache_dir: Optional[PathLike] = None,
             local_files_only: Optional[bool] = None, repo_id: Optional[str] = None,
             arch: Optional[ArchConfig] = None, stp_cache_dir: Optional[PathLike] = None,
             token: Union[str, bool, None] = None, compile: bool = False) -> STPEncoder:
    """A frozen, eval-mode STP encoder whose ``forward`` returns [CLS] features.

    Args:
        name_or_path: a registry name (``"vit-b16"``), ``"hf-hub:owner/repo[@revision]"`` in
            stp_hub's format, or a local path to any published file (training checkpoint,
            ``stp_vitb.pth``, ``stp_vitb_encoder.pth``), a bare state dict, a ``.safetensors``
            file, or a directory written by :func:`save_pretrained`.
        pretrained: ``False`` builds the architecture with random weights (registry names only).
        device, dtype: where and in which precision (``"fp32"``, ``"bf16"``, ``"fp16"``) the
            weights live. The cast happens once, at load time.
        revision, repo_id: hub overrides (also ``STP_HUB_REVISION`` / ``STP_HUB_REPO_ID``).
        cache_dir, local_files_only, token: passed to ``huggingface_hub.hf_hub_download``.
        arch: the architecture of a bare state dict whose head count cannot be inferred.
        stp_cache_dir: stp_hub's cache of converted safetensors (default ``STP_HUB_CACHE``).
        compile: run ``forward``/``extract`` through ``torch.compile`` (see
            :meth:`STPEncoder.compile_for_inference`; falls back to eager with a warning).
    """
    if compile:
        return load_stp(name_or_path, pretrained=pretrained, device=device, dtype=dtype, revision=revision,
                        cache_dir=cache_dir, local_files_only=local_files_only, repo_id=repo_id, arch=arch,
                        stp_cache_dir=stp_cache_dir, token=token).compile_for_inference()
    spec = os.fspath(name_or_path)
    cast = resolve_dtype(dtype)  # safetensors are cast while read: a bf16 load never holds the fp32 file
    if spec.startswith(HF_HUB_PREFIX):
        repo, _, rev = spec[len(HF_HUB_PREFIX):].partition("@")
        files = hub.fetch_repo_files(repo, ["model.safetensors"], optional=["config.json"],
                                     revision=rev or revision, cache_dir=cache_dir,
                                     local_files_only=local_files_only, token=token)
        ckpt = _read_hub_repo(files, cast)
        return _build(ckpt, arch, None, device, dtype, {"source": spec, "identity": _etag_identity(files)})

    if is_registered(spec):
        variant = get_variant(spec)
        if not pretrained:
            return build_encoder(variant.arch, data_config=variant.data, name=variant.name,
                                 device=device, dtype=dtype)
        source = resolve_source(variant, repo_id=repo_id, revision=revision)
        rf = hub.fetch_published(source, cache_dir=cache_dir, local_files_only=local_files_only, token=token,
                                 what=f"the pretrained weights of {variant.name!r}")
        sd, info = load_encoder_file(rf, arch or variant.arch, stp_cache_dir, dtype=cast)
        return _finish(sd, info.pop("_arch"), variant.data, variant.name, device, dtype, info)

    path = Path(spec).expanduser()
    if path.exists():
        if not pretrained:
            raise ValueError("pretrained=False only applies to model names; a path always loads its weights")
        rf = hub.ResolvedFile(path, "")
        if path.is_dir() or _is_safetensors_path(path):
            ckpt = read_checkpoint(path, dtype=cast)
            return _build(ckpt, arch, None, device, dtype, {"source": str(path)})
        sd, info = load_encoder_file(rf, arch, stp_cache_dir, dtype=cast)
        return _finish(sd, info.pop("_arch"), None, None, device, dtype, info)

    if any(h in spec for h in _PATH_HINTS):
        close = suggest_names(spec)
        hint = f" (did you mean the model name {close[0]!r}?)" if close else ""
        raise CheckpointError(f"no checkpoint at {spec}: the path does not exist{hint}")
    get_variant(spec)  # raises UnknownModelError with a did-you-mean hint
    raise UnknownModelError(spec)  # pragma: no cover


def _is_safetensors_path(path: Path) -> bool:
    return path.suffix == ".safetensors"


def _etag_identity(files: Dict[str, Path]) -> str:
    p = files["model.safetensors"]
    etag = hub.hub_blob_etag(p)
    return f"etag:{etag}" if etag else ""


def _read_hub_repo(files: Dict[str, Path], dtype: Optional[torch.dtype] = None) -> Checkpoint:
    # The snapshot folder holds config.json next to model.safetensors: read it as a directory.
    return read_checkpoint(files["model.safetensors"].parent, dtype=dtype)


def load_encoder_file(rf: hub.ResolvedFile, arch: Optional[ArchConfig], stp_cache_dir: Optional[PathLike] = None,
                      *, dtype: Optional[torch.dtype] = None) -> Tuple[Dict[str, torch.Tensor], Dict[str, Any]]:
    """Checked encoder tensors of a ``.pth``-family file, through the converted cache.

    The first read converts the encoder to safetensors in stp_hub's cache; later reads are
    memory-mapped from there (or, with a ``dtype``, read and cast tensor by tensor). A file
    that fails to read is evicted from the hub cache if it came from there, so a bad download
    never poisons later calls.
    """
    identity = rf.identity or hub.local_identity(rf.path, stp_cache_dir)
    cache = hub.ConvertedCache(stp_cache_dir)
    info: Dict[str, Any] = {"source": rf.describe(), "identity": identity, "file": str(rf.path)}
    cached = cache.lookup(identity)
    if cached is not None:
        try:
            ckpt = read_checkpoint(cached, dtype=dtype)
            sd, found_arch = encoder_state_dict(ckpt, arch or ckpt.arch)
            info.update(converted=str(cached), container=ckpt.metadata.get("source_container", "?"),
                        _arch=found_arch)
            return sd, info
        except CheckpointError as e:
            logger.warning("cached conversion %s is unusable (%s); converting again", cached, e)
            cache.discard(identity)
    try:
        hub.verify_download(rf)
        ckpt = read_checkpoint(rf.path)
        sd, found_arch = encoder_state_dict(ckpt, arch or ckpt.arch)
    except CheckpointError as e:
        if rf.from_hub and not isinstance(e, hub.DownloadVerificationError):
            hub.evict_hub_file(rf)
            raise CheckpointError(f"{e} (downloaded from {rf.describe()}; the bad copy was removed from the "
                                  "cache, so the next call downloads it again)") from None
        raise
    info.update(container=ckpt.container, epoch=ckpt.metadata.get("epoch", ckpt.metadata.get("source_epoch")),
                _arch=found_arch)
    slot = cache.slot(identity)
    try:
        data = (variant_for_arch(found_arch).data if variant_for_arch(found_arch) else DataConfig())
        save_safetensors_atomic(sd, slot, safetensors_metadata(found_arch, data, source=rf.describe(),
                                                              identity=identity, source_container=ckpt.container))
        info["converted"] = str(cache.commit(identity, rf.describe()))
    except OSError as e:  # a read-only or full cache must not stop the load
        logger.warning("could not cache a safetensors copy at %s: %s", slot, e)
    return sd, info


def _build(ckpt: Checkpoint, arch: Optional[ArchConfig], name: Optional[str], device, dtype,
           info: Dict[str, Any]) -> STPEncoder:
    sd, found_arch = encoder_state_dict(ckpt, arch or ckpt.arch)
    info = {**info, "container": ckpt.container}
    return _finish(sd, found_arch, ckpt.data_config, name or ckpt.metadata.get("config", {}).get("stp_hub", {}).get(
        "model_name"), device, dtype, info)


def _finish(sd: Dict[str, torch.Tensor], arch: ArchConfig, data: Optional[DataConfig], name: Optional[str],
            device, dtype, info: Dict[str, Any]) -> STPEncoder:
    info.pop("_arch", None)
    variant = variant_for_arch(arch)
    if data is None:
        data = variant.data if variant else DataConfig(input_size=(arch.img_size, arch.img_size))
    if name is None and variant is not None:
        name = variant.name
    enc = build_encoder(arch, sd, data_config=data, name=name, device=device, dtype=dtype)
    enc.source_info = info
    return enc


# ---------------------------------------------------------------------------- saving
def save_pretrained(enc: STPEncoder, save_directory: PathLike, *, card: Union[bool, str] = True) -> Path:
    """Write stp_hub's format: ``config.json`` + ``model.safetensors`` (+ a ``README.md`` card).

    Weights are saved in float32 whatever the module's dtype, so a reload is bit-identical
    to a float32 model. Each file is written atomically.
    """
    if not isinstance(enc, STPEncoder):
        raise TypeError(f"save_pretrained expects an STPEncoder, got {type(enc).__name__}")
    if enc.num_classes:  # stp_hub's format is the published encoder layout: no classifier
        raise ValueError(f"this encoder has a {enc.num_classes}-class head, which stp_hub's format cannot hold; "
                         "save the head separately (e.g. torch.save(enc.head.state_dict(), 'head.pt')) and call "
                         "enc.reset_classifier(0) before save_pretrained")
    variant = variant_for_arch(enc.arch)
    timm_name = variant.timm_name if variant else None
    sd = {k: v.detach().to("cpu", torch.float32) for k, v in enc.state_dict().items()}
    config = stp_hub_config(enc.arch, enc.data_config, name=enc.model_name, timm_name=timm_name,
                            source=enc.source_info)
    meta = safetensors_metadata(enc.arch, enc.data_config, source=str(enc.source_info.get("source", "")))
    text: Optional[str] = None
    if card:
        text = card if isinstance(card, str) else _default_card(enc)
    return write_stp_hub_dir(sd, save_directory, config, meta, text)


def _default_card(enc: STPEncoder) -> Optional[str]:
    """A generic card naming the weights' source; never the published card.

    A saved model may have been fine-tuned or post-pre-trained since it was loaded, and
    stp_hub cannot tell, so copying the paper's results onto it would misattribute them.
    """
    from .cards import render_model_card

    variant = variant_for_arch(enc.arch)
    name = enc.model_name if enc.model_name and is_registered(enc.model_name) else (variant.name if variant else None)
    if name is None:  # an unregistered architecture: no card rather than a wrong one
        return None
    return render_model_card(name, base_model=str(enc.source_info.get("source") or "unknown source"))


def convert(src: PathLike, dst_dir: PathLike, *, arch: Optional[ArchConfig] = None,
            overwrite: bool = False, **load_kwargs: Any) -> Path:
    """Turn any published file (or registry name) into stp_hub's format in ``dst_dir``."""
    dst = Path(dst_dir)
    if dst.exists() and any(dst.iterdir()) and not overwrite:
        raise FileExistsError(f"{dst} exists and is not empty; choose another folder or pass overwrite=True "
                              "(--force on the command line)")
    enc = load_stp(src, arch=arch, **load_kwargs)
    return save_pretrained(enc, dst)


def variant_summary(variant: ModelVariant) -> Dict[str, Any]:
    """What ``stp-hub info`` prints: sources, data config and parameter count."""
    from .layout import count_parameters, encoder_layout, full_layout

    src = resolve_source(variant) if variant.source is not None else None  # with STP_HUB_* overrides
    return {
        "name": variant.name,
        "description": variant.description,
        "architecture": variant.arch.to_dict(),
        "encoder_parameters": count_parameters(encoder_layout(variant.arch)),
        "encoder_tensors": len(encoder_layout(variant.arch)),
        "pretraining_parameters": count_parameters(full_layout(variant.arch, variant.decoder)),
        "published_weights": None if src is None else {
            "repo_id": src.repo_id, "revision": src.revision, "files": list(src.filenames)},
        "data_config": variant.data.to_dict(),
        "timm_name": variant.timm_name,
    }
