"""The STP (post-)pre-training loop: one process or many (``torchrun``), resumable to the step.

``train(TrainConfig(...))`` runs the paper's recipe (MAE's): AdamW (0.9, 0.95), weight decay
0.05 on matrices only, ``lr = blr * effective batch / 256`` with per-step linear warmup and
cosine decay, gradient accumulation, bf16 autocast (or fp16 + GradScaler on CUDA, or fp32),
optional gradient clipping; DDP over gloo (CPU) or NCCL (GPU) with a distributed sampler;
rank 0 alone logs (``log.jsonl``, TensorBoard when installed, a tqdm bar) and saves atomic
checkpoints (see :mod:`stp_hub.pretrain.checkpointing`).

Reproducibility is by construction rather than by replaying RNG streams:

* a sample is a pure function of ``(seed, epoch, dataset index)`` (the datasets' contract);
* the epoch's order is a pure function of ``(seed, epoch)`` (the sampler);
* the masking noise of a sample is a pure function of ``(seed, epoch, position of the sample
  in the epoch's global order)``.

So a resumed run sees exactly the batches and masks an uninterrupted run would, whatever
the number of DataLoader workers, and a 2-process run with batch B per process sees the
same global batches and masks as one process with batch 2B (its gradients match). RNG
states are still saved and restored per rank, for any other randomness.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, Iterator, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np
import torch
from torch.utils.data import DataLoader, DistributedSampler

from .._atomic import atomic_write_bytes, remove_stale_temp_files
from ..errors import STPHubError
from ..registry import ArchConfig, DecoderConfig, get_variant, is_registered, list_models
from . import checkpointing as ckio
from .optim import absolute_lr, build_optimizer, cosine_lr, set_lr

logger = logging.getLogger("stp_hub.pretrain")

__all__ = ["TrainConfig", "ConfigError", "Trainer", "train", "resolve_arch", "config_for_resume",
           "mask_noise", "PairSampler", "configure_attention", "ATTENTION_MODES", "ARCH_PRESETS", "PRECISIONS", "LOG_NAME", "RUN_CONFIG_NAME"]

PRECISIONS = ("bf16", "fp16", "fp32")
ATTENTION_MODES = ("auto", "fused", "math")
SAMPLINGS = ("paper", "fixed")
DATA_KINDS = ("auto", "video", "frames", "egoclip", "demos")
LOG_NAME = "log.jsonl"
RUN_CONFIG_NAME = "run_config.json"

#: Named architectures for smoke runs and tests, besides the registry's ``vit-b16`` etc.:
#: ``(encoder fields, decoder fields)``; the encoder's ``img_size`` follows ``input_size``.
#: ``tiny`` uses 8-px patches so that a 64-px frame still has 64 patches (3 visible at 95 %).
ARCH_PRESETS: Dict[str, Tuple[Dict[str, Any], Dict[str, Any]]] = {
    "tiny": ({"patch_size": 8, "embed_dim": 64, "depth": 2, "num_heads": 4},
             {"embed_dim": 32, "depth": 2, "num_heads": 4}),
}

#: Options whose change makes a resumed run a different run: refused.
_STRUCTURAL = ("arch", "decoder", "temporal_decoder", "batch_size", "accum_iter", "world_size", "seed")
#: Options whose change alters the loss trajectory: allowed on resume, with a warning.
_TRAJECTORY = ("epochs", "warmup_epochs", "blr", "lr", "min_lr", "weight_decay", "betas", "clip_grad",
               "mask_ratio_current", "mask_ratio_future", "loss_weights", "norm_pix_loss", "interval",
               "sampling", "input_size", "precision", "augment", "data", "data_kind")


class ConfigError(STPHubError, ValueError):
    """A configuration problem found before training starts (the CLI exits with code 2)."""


# ============================================================================ configuration
@dataclass
class TrainConfig:
    """Everything a run depends on. Plain values only, so it round-trips through JSON and checkpoints.

    ``batch_size`` is per process; ``effective_batch`` (optional) is the global batch
    ``batch_size * accum_iter * world_size`` and, when given, determines ``batch_size``.
    ``lr`` (absolute) overrides ``blr``. ``sampling="fixed"`` uses an exact frame
    ``interval`` for every clip longer than it (post-pre-training on short robot demos);
    ``"paper"`` is the paper's long/short-clip rule. ``max_steps`` stops early without
    changing the schedule (which always spans ``epochs``).
    """

    data: Optional[str] = None
    out: Optional[str] = None
    data_kind: str = "auto"
    data_root: Optional[str] = None
    arch: str = "vit-b16"
    decoder: Optional[str] = None
    epochs: int = 50
    warmup_epochs: float = 5.0
    batch_size: Optional[int] = None
    effective_batch: Optional[int] = None
    accum_iter: int = 1
    blr: float = 1.5e-4
    lr: Optional[float] = None
    min_lr: float = 0.0
    weight_decay: float = 0.05
    betas: Tuple[float, float] = (0.9, 0.95)
    clip_grad: Optional[float] = None
    interval: int = 16
    sampling: str = "paper"
    input_size: int = 224
    augment: bool = True
    mask_ratio_current: float = 0.75
    mask_ratio_future: float = 0.95
    loss_weights: Tuple[float, float] = (1.0, 1.0)
    norm_pix_loss: bool = True
    temporal_decoder: str = "self-cross"
    precision: str = "bf16"
    device: str = "auto"
    num_workers: int = 8
    save_every: int = 1000
    keep_last: Optional[int] = None
    log_every: int = 10
    seed: int = 0
    init: Optional[str] = None
    init_encoder: Optional[str] = None
    resume: Optional[str] = None
    max_steps: Optional[int] = None
    grad_checkpointing: bool = False
    attention: str = "auto"
    tensorboard: Optional[bool] = None
    progress: bool = True
    offline: bool = False
    revision: Optional[str] = None

    DEFAULT_BATCH = 64

    def to_dict(self) -> Dict[str, Any]:
        d = dataclasses.asdict(self)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "TrainConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        kw = {k: v for k, v in d.items() if k in known}
        for k in ("betas", "loss_weights"):
            if k in kw and kw[k] is not None:
                kw[k] = tuple(float(x) for x in kw[k])
        return cls(**kw)

    def replace(self, **changes: Any) -> "TrainConfig":
        return dataclasses.replace(self, **changes)

    # ------------------------------------------------------------------ checks without I/O
    def validate(self) -> None:
        """Raise :class:`ConfigError` for values that cannot work, naming the option and a fix."""
        def bad(msg: str) -> None:
            raise ConfigError(msg)

        if self.data is None and self.resume is None:
            bad("no training data: pass --data PATH (a folder of videos, frame folders or demo episodes, "
                "or an EgoClip .csv)")
        if self.out is None and self.resume is None:
            bad("no run directory: pass --out RUN_DIR")
        if self.data_kind not in DATA_KINDS:
            bad(f"--data-kind must be one of {', '.join(DATA_KINDS)}, got {self.data_kind!r}")
        if self.sampling not in SAMPLINGS:
            bad(f"--sampling must be 'paper' or 'fixed', got {self.sampling!r}")
        if self.precision not in PRECISIONS:
            bad(f"--precision must be one of {', '.join(PRECISIONS)}, got {self.precision!r}")
        if self.attention not in ATTENTION_MODES:
            bad(f"--attention must be one of {', '.join(ATTENTION_MODES)}, got {self.attention!r}")
        if self.device not in ("auto", "cpu", "cuda"):
            bad(f"--device must be auto, cpu or cuda, got {self.device!r}")
        for name in ("epochs", "accum_iter", "input_size", "interval", "save_every", "log_every"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                bad(f"--{name.replace('_', '-')} must be a positive integer, got {v!r}")
        for name in ("batch_size", "effective_batch", "max_steps"):
            v = getattr(self, name)
            if v is not None and (not isinstance(v, int) or isinstance(v, bool) or v < 1):
                bad(f"--{name.replace('_', '-')} must be a positive integer, got {v!r}")
        if self.num_workers < 0:
            bad(f"--num-workers must be >= 0, got {self.num_workers}")
        if not 0 <= self.warmup_epochs <= self.epochs:
            bad(f"--warmup-epochs ({self.warmup_epochs}) must be between 0 and --epochs ({self.epochs})")
        if self.blr <= 0 or (self.lr is not None and self.lr <= 0):
            bad("the learning rate must be positive (--blr / --lr)")
        if self.min_lr < 0:
            bad(f"--min-lr must be >= 0, got {self.min_lr}")
        if self.weight_decay < 0:
            bad(f"--weight-decay must be >= 0, got {self.weight_decay}")
        if len(self.betas) != 2 or not all(0 <= b < 1 for b in self.betas):
            bad(f"betas must be two numbers in [0, 1), got {self.betas}")
        if self.clip_grad is not None and self.clip_grad <= 0:
            bad(f"--clip-grad must be positive, got {self.clip_grad}")
        for name in ("mask_ratio_current", "mask_ratio_future"):
            r = getattr(self, name)
            if not 0 < r < 1:
                bad(f"--{name.replace('_', '-')} must be in (0, 1), got {r}")
        if len(self.loss_weights) != 2 or min(self.loss_weights) < 0 or max(self.loss_weights) <= 0:
            bad(f"loss weights must be two non-negative numbers, not both 0, got {self.loss_weights}")
        if self.init is not None and self.init_encoder is not None:
            bad("pass either --init (encoder + decoders, post-pre-training) or --init-encoder (encoder only, "
                "fresh decoders), not both")
        if self.keep_last is not None and self.keep_last < 0:
            bad(f"--keep-last must be >= 0, got {self.keep_last}")


def _parse_spec(text: str, what: str) -> Dict[str, Any]:
    """A JSON object or ``key=value[,key=value]`` (values parsed as JSON: numbers, booleans)."""
    text = text.strip()
    if text.startswith("{"):
        try:
            d = json.loads(text)
        except json.JSONDecodeError as e:
            raise ConfigError(f"the {what} spec is not valid JSON ({e.msg} at character {e.pos}): {text}") from None
        if not isinstance(d, dict):
            raise ConfigError(f"the {what} spec must be a JSON object, got {text}")
        return d
    out: Dict[str, Any] = {}
    for part in filter(None, (p.strip() for p in text.split(","))):
        key, sep, value = part.partition("=")
        if not sep:
            raise ConfigError(f"cannot read {part!r} in the {what} spec {text!r}: expected key=value pairs "
                              "separated by commas, or a JSON object")
        try:
            out[key.strip()] = json.loads(value)
        except json.JSONDecodeError:
            out[key.strip()] = value.strip()
    return out


def _build(cls: Any, fields: Mapping[str, Any], what: str) -> Any:
    known = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(fields) - set(known))
    if unknown:
        raise ConfigError(f"unknown {what} field(s) {', '.join(unknown)}; valid fields: {', '.join(known)}")
    try:
        return cls(**fields)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"invalid {what}: {e}") from None


def resolve_arch(spec: str, decoder_spec: Optional[str] = None,
                 input_size: int = 224) -> Tuple[ArchConfig, DecoderConfig]:
    """``--arch`` / ``--decoder`` to configs.

    ``spec`` is a registry name (``vit-b16``: published layout, 224 px table), a preset
    (:data:`ARCH_PRESETS`, e.g. ``tiny``), or a JSON object / ``key=value`` list of
    :class:`~stp_hub.registry.ArchConfig` fields (``img_size`` defaults to ``input_size``).
    ``decoder_spec`` (same syntax, :class:`~stp_hub.registry.DecoderConfig` fields) overrides
    the decoder, which otherwise is the variant's or preset's (the paper's 512/8/16).
    """
    spec = str(spec).strip()
    dec_fields: Dict[str, Any] = {}
    if is_registered(spec):
        v = get_variant(spec)
        arch, dec_fields = v.arch, dataclasses.asdict(v.decoder)
    elif spec in ARCH_PRESETS or spec.startswith("{") or "=" in spec:
        if spec in ARCH_PRESETS:
            fields, dec_fields = ARCH_PRESETS[spec]
        else:
            fields = _parse_spec(spec, "architecture")
        p = fields.get("patch_size", ArchConfig.patch_size)
        if "img_size" not in fields and isinstance(p, int) and p > 0 and input_size % p:
            raise ConfigError(f"--input-size {input_size} is not a multiple of the patch size {p}; use e.g. "
                              f"{max(p, round(input_size / p) * p)}")
        arch = _build(ArchConfig, {"img_size": input_size, **fields}, "architecture")
    else:
        names = list_models() + sorted(ARCH_PRESETS)
        raise ConfigError(f"unknown architecture {spec!r}: use one of {', '.join(names)}, or a spec such as "
                          "'embed_dim=384,depth=12,num_heads=6' or a JSON object of ArchConfig fields")
    if decoder_spec:
        dec_fields = {**dec_fields, **_parse_spec(decoder_spec, "decoder")}
    return arch, _build(DecoderConfig, dec_fields, "decoder")


def config_for_resume(resume: Union[str, "os.PathLike[str]"], **given: Any) -> TrainConfig:
    """The configuration to continue a run: the checkpoint's own ``args``, updated with ``given``.

    Options not given on the command line are taken from the run being resumed, so
    ``stp-pretrain train --resume RUN_DIR`` is enough; ``out`` defaults to the checkpoint's folder.
    """
    try:
        path = ckio.find_checkpoint(resume)
        obj = ckio.load_checkpoint(path, mmap=True)
    except STPHubError as e:
        raise ConfigError(str(e)) from None
    if not ckio.is_run_checkpoint(obj):
        raise ConfigError(f"{path} is not a stp-pretrain checkpoint (no resume state); to start from its weights "
                          "use --init PATH instead of --resume")
    base = TrainConfig.from_dict(obj.get("args") or {})
    cfg = base.replace(**{k: v for k, v in given.items() if v is not None}, resume=str(path))
    if given.get("out") is None:
        cfg = cfg.replace(out=str(path.parent))
    return cfg


# ============================================================================ attention kernels
def configure_attention(model: "torch.nn.Module", mode: str, device: torch.device) -> bool:
    """Choose fused (``scaled_dot_product_attention``) or explicit ``softmax(q k^T) v`` attention.

    ``"auto"`` picks fused on GPU and explicit on CPU: PyTorch's CPU flash-attention *backward*
    is slow for the short sequences of MAE-style training (measured fwd+bwd, bf16, one thread:
    50 visible tokens 18.7 vs 3.4 ms, the 10 of a 95 %-masked frame 7.7 vs 1.0 ms, the
    decoders' 197 tokens 68 vs 40 ms per call), which makes the CPU STP step ~1.4x faster.
    Sets the ``fused_attn`` switch of every attention module that has one (the
    blocks' ``Attention`` and the decoders' cross-attention). Returns whether fused is used.
    """
    fused = device.type == "cuda" if mode == "auto" else mode == "fused"
    for m in model.modules():
        if hasattr(m, "fused_attn"):
            m.fused_attn = fused
    return fused


# ============================================================================ data order and masks
class PairSampler(DistributedSampler):
    """``DistributedSampler`` that yields ``(epoch, index)`` and can start part-way into an epoch.

    Yielding the epoch reaches datasets inside persistent DataLoader workers (which never see
    a later ``set_epoch``); :meth:`set_start` skips the samples a resumed run already used.
    """

    def __init__(self, dataset: Any, num_replicas: int, rank: int, seed: int, shuffle: bool = True) -> None:
        super().__init__(dataset, num_replicas=num_replicas, rank=rank, shuffle=shuffle, seed=seed, drop_last=False)
        self.start = 0

    def set_start(self, n_samples: int) -> None:
        """Skip the first ``n_samples`` of this process's share of the current epoch."""
        self.start = int(n_samples)

    def __iter__(self) -> Iterator[Tuple[int, int]]:  # type: ignore[override]
        epoch = self.epoch
        for i in list(super().__iter__())[self.start:]:
            yield (epoch, int(i))

    def __len__(self) -> int:
        return self.num_samples - self.start


def mask_noise(seed: int, epoch: int, positions: Sequence[int], num_patches: int,
               device: Union[str, torch.device, None] = None) -> Tuple[torch.Tensor, torch.Tensor]:
    """Masking noise ``(noise_current, noise_future)``, each ``(N, L)``, for the given samples.

    Sample ``n``'s rows depend only on ``(seed, epoch, positions[n])`` (its position in the
    epoch's global order), so they do not depend on the batch split, the process count or
    where a run was resumed.
    """
    rows = []
    for pos in positions:
        words = np.random.SeedSequence([int(seed), int(epoch), int(pos), 0x53545020]).generate_state(2, np.uint32)
        g = torch.Generator().manual_seed(int(words[0]) << 32 | int(words[1]))
        rows.append(torch.rand(2, num_patches, generator=g))
    noise = torch.stack(rows, 1)  # (2, N, L)
    if device is not None:
        noise = noise.to(device, non_blocking=True)
    return noise[0], noise[1]


# ============================================================================ distributed
@dataclass
class DistInfo:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")
    initialized_here: bool = False

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def setup_distributed(device: str = "auto") -> DistInfo:
    """Join the ``torchrun`` process group (gloo on CPU, NCCL on GPU), or run alone without one."""
    import torch.distributed as dist

    world = int(os.environ.get("WORLD_SIZE", "1"))
    cuda = torch.cuda.is_available() and device in ("auto", "cuda")
    if device == "cuda" and not torch.cuda.is_available():
        raise ConfigError("--device cuda was requested but no CUDA GPU is available; use --device cpu")
    if world <= 1:
        return DistInfo(device=torch.device("cuda", torch.cuda.current_device()) if cuda else torch.device("cpu"))
    try:
        rank, local = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    except KeyError:
        raise ConfigError("WORLD_SIZE is set but RANK is not: start multi-process runs with torchrun") from None
    if cuda:
        torch.cuda.set_device(local)
    here = False
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if cuda else "gloo")
        here = True
    return DistInfo(rank=rank, world_size=world, local_rank=local,
                    device=torch.device("cuda", local) if cuda else torch.device("cpu"), initialized_here=here)


def _all_reduce(t: torch.Tensor, dist_info: DistInfo, op: str = "sum") -> torch.Tensor:
    if dist_info.distributed:
        import torch.distributed as dist

        dist.all_reduce(t, op=dist.ReduceOp.SUM)
        if op == "mean":
            t /= dist_info.world_size
    return t


# ============================================================================ the trainer
class Trainer:
    """Builds everything from a :class:`TrainConfig`; :meth:`fit` runs, :meth:`train_step` is one step.

    ``setup()`` does all the checking and building (data, model, optimizer, resume) before
    the first step, so every configuration problem surfaces as a :class:`ConfigError`.
    """

    def __init__(self, cfg: TrainConfig) -> None:
        self.cfg = cfg
        self.dist = DistInfo()
        self.start_step = 0
        self.history: List[Dict[str, Any]] = []
        self._ready = False
        self._log_fh: Any = None
        self._tb: Any = None
        self.epoch_failed = 0
        self.last_checkpoint: Optional[Path] = None

    # ------------------------------------------------------------------ setup
    def setup(self) -> "Trainer":
        if self._ready:
            return self
        from ..errors import CheckpointError, NoPretrainedWeightsError, UnknownModelError, WeightsUnavailableError
        from .data import DatasetUnreadableError

        try:
            self._setup()
        except ConfigError:
            self.close()
            raise
        except (FileNotFoundError, NotADirectoryError, CheckpointError, UnknownModelError, NoPretrainedWeightsError,
                WeightsUnavailableError, DatasetUnreadableError, ValueError) as e:
            self.close()
            raise ConfigError(" ".join(str(e).split()) or type(e).__name__) from e
        self._ready = True
        return self

    def _setup(self) -> None:
        cfg = self.cfg
        cfg.validate()
        self.dist = d = setup_distributed(cfg.device)
        self.device = d.device
        if cfg.precision == "fp16" and self.device.type != "cuda":
            raise ConfigError("--precision fp16 needs a CUDA GPU (it uses a GradScaler); on CPU use bf16 or fp32")
        self.arch, self.decoder = resolve_arch(cfg.arch, cfg.decoder, cfg.input_size)
        p = self.arch.patch_size
        if cfg.input_size % p:
            raise ConfigError(f"--input-size {cfg.input_size} is not a multiple of the patch size {p}; use e.g. "
                              f"{max(p, round(cfg.input_size / p) * p)}")
        self.num_patches = (cfg.input_size // p) ** 2
        self._resolve_batch()
        self.peak_lr = float(cfg.lr) if cfg.lr is not None else absolute_lr(cfg.blr, self.effective_batch)

        resume_obj = self._load_resume() if cfg.resume else None
        self._build_data()
        self.model = self._build_model()
        self.optimizer = build_optimizer(self.model, self.peak_lr, cfg.weight_decay, cfg.betas)
        self.scaler = torch.amp.GradScaler(self.device.type, enabled=cfg.precision == "fp16")
        if resume_obj is not None:
            self._restore(resume_obj)
        self.net: torch.nn.Module = self.model
        if d.distributed:
            from torch.nn.parallel import DistributedDataParallel as DDP

            import inspect

            # The only buffers are the fixed sin-cos tables: identical everywhere, never synced per step.
            sync = ({"forward_sync_buffers": False} if "forward_sync_buffers" in inspect.signature(DDP).parameters
                    else {"broadcast_buffers": False})
            self.net = DDP(self.model, device_ids=[d.local_rank] if self.device.type == "cuda" else None,
                           gradient_as_bucket_view=True, **sync)
        self.run_dir = Path(cfg.out).expanduser() if cfg.out else Path(cfg.resume).parent
        if d.is_main:
            self._open_run_dir()

    def _resolve_batch(self) -> None:
        cfg, w = self.cfg, self.dist.world_size
        if cfg.effective_batch is not None:
            per = cfg.accum_iter * w
            if cfg.effective_batch % per:
                raise ConfigError(f"--effective-batch {cfg.effective_batch} is not divisible by accum-iter x "
                                  f"processes = {cfg.accum_iter} x {w} = {per}; choose a multiple of {per}")
            b = cfg.effective_batch // per
            if cfg.batch_size is not None and cfg.batch_size != b:
                raise ConfigError(f"--batch-size {cfg.batch_size} contradicts --effective-batch {cfg.effective_batch} "
                                  f"(= {b} per process x {cfg.accum_iter} accumulation x {w} processes); pass one")
            self.batch_size = b
        else:
            self.batch_size = cfg.batch_size or TrainConfig.DEFAULT_BATCH
        self.effective_batch = self.batch_size * cfg.accum_iter * w

    def _build_data(self) -> None:
        from .data import FrameSampling, build_dataset

        cfg, d = self.cfg, self.dist
        data = cfg.data
        if data is None:
            raise ConfigError("no training data: pass --data PATH")
        head, sep, tail = data.partition(":")
        path = tail if sep and head in DATA_KINDS else data  # "video:PATH" names the kind
        if not os.path.exists(os.path.expanduser(path)):
            raise ConfigError(f"--data {data}: no such file or folder")
        sampling = FrameSampling.fixed(cfg.interval) if cfg.sampling == "fixed" else FrameSampling(interval=cfg.interval)
        kwargs: Dict[str, Any] = {"size": cfg.input_size, "augment": cfg.augment, "sampling": sampling,
                                  "seed": cfg.seed}
        if cfg.data_root:
            kwargs["root"] = cfg.data_root
        self.dataset = build_dataset(os.path.expanduser(data), source=None if cfg.data_kind == "auto" else cfg.data_kind,
                                     **kwargs)
        n = len(self.dataset)
        self.sampler = PairSampler(self.dataset, d.world_size, d.rank, seed=cfg.seed)
        per_rank = self.sampler.num_samples
        need = self.batch_size * cfg.accum_iter
        if per_rank < need:
            where = f" over {d.world_size} processes" if d.distributed else ""
            raise ConfigError(f"the batch ({self.batch_size} per process x {cfg.accum_iter} accumulation = {need} "
                              f"clips) is larger than the {per_rank} clips each process gets from the dataset of {n} "
                              f"clips{where}; lower --batch-size / --accum-iter or add data")
        self.micro_per_epoch = per_rank // self.batch_size
        self.steps_per_epoch = self.micro_per_epoch // cfg.accum_iter
        self.total_steps = self.steps_per_epoch * cfg.epochs
        g = torch.Generator().manual_seed(cfg.seed)
        self.loader = DataLoader(self.dataset, batch_size=self.batch_size, sampler=self.sampler, drop_last=True,
                                 num_workers=cfg.num_workers, pin_memory=self.device.type == "cuda",
                                 persistent_workers=cfg.num_workers > 0, generator=g)

    def _model_options(self) -> Dict[str, Any]:
        cfg = self.cfg
        return {"mask_ratio_current": cfg.mask_ratio_current, "mask_ratio_future": cfg.mask_ratio_future,
                "loss_weights": tuple(cfg.loss_weights), "norm_pix_loss": cfg.norm_pix_loss,
                "temporal_decoder": cfg.temporal_decoder}

    def _build_model(self) -> "torch.nn.Module":
        from .model import STPPretrainModel, load_pretrain_model

        cfg = self.cfg
        opts = self._model_options()
        torch.manual_seed(cfg.seed)  # a from-scratch init is a function of the seed
        hub = {"local_files_only": True if cfg.offline else None, "revision": cfg.revision}
        if cfg.resume:
            model = STPPretrainModel(self.arch, self.decoder, **opts)  # weights come from the checkpoint
        elif cfg.init is not None:
            if is_registered(cfg.init):
                v = get_variant(cfg.init)
                if (v.arch, v.decoder) != (self.arch, self.decoder):
                    raise ConfigError(f"--init {cfg.init} brings its own architecture; pass --arch {cfg.init} (or "
                                      "leave --arch and --decoder out)")
                model = load_pretrain_model(cfg.init, **hub, **opts)
            else:
                path = os.path.expanduser(cfg.init)
                if not os.path.exists(path):
                    raise ConfigError(f"--init {cfg.init}: no such checkpoint file (or unknown model name; known: "
                                      f"{', '.join(list_models(pretrained=True))})")
                model = load_pretrain_model(path, arch=self.arch, decoder=self.decoder, **opts)
        elif cfg.init_encoder is not None:
            path = os.path.expanduser(cfg.init_encoder)
            if not os.path.exists(path):
                raise ConfigError(f"--init-encoder {cfg.init_encoder}: no such checkpoint file")
            model = load_pretrain_model(None, arch=self.arch, init_encoder=path, decoder=self.decoder, **opts)
        else:
            model = STPPretrainModel(self.arch, self.decoder, **opts)
        if cfg.grad_checkpointing:
            model.set_grad_checkpointing(True)
        self.fused_attention = configure_attention(model, cfg.attention, self.device)
        return model.to(self.device).train()

    # ------------------------------------------------------------------ resume
    def _load_resume(self) -> Dict[str, Any]:
        cfg = self.cfg
        try:
            path = ckio.find_checkpoint(cfg.resume)
            obj = ckio.load_checkpoint(path)
        except STPHubError as e:
            raise ConfigError(str(e)) from None
        if not ckio.is_run_checkpoint(obj):
            raise ConfigError(f"{path} is not a stp-pretrain checkpoint (no resume state); to start from its "
                              "weights use --init PATH instead of --resume")
        state = obj["stp_pretrain"]
        old = TrainConfig.from_dict(obj.get("args") or {})
        mine = self._resolved(self.cfg, self.dist.world_size)
        theirs = self._resolved(old, int(state.get("world_size", 1)), arch=state.get("arch"),
                                decoder=state.get("decoder"))
        hard = [k for k in _STRUCTURAL if mine.get(k) != theirs.get(k)]
        if hard:
            diffs = "; ".join(f"{k}: checkpoint {theirs.get(k)!r}, now {mine.get(k)!r}" for k in hard)
            raise ConfigError(f"cannot resume {path}: {diffs}. Resume with the run's own settings (omit those "
                              "options, they are read from the checkpoint) or start a new run")
        soft = [k for k in _TRAJECTORY if mine.get(k) != theirs.get(k)]
        if soft and self.dist.is_main:
            logger.warning("resuming %s with changed %s: the loss trajectory will differ from the original run",
                           path, ", ".join(f"{k} ({theirs.get(k)!r} -> {mine.get(k)!r})" for k in soft))
        self.resume_path = path
        return obj

    def _resolved(self, cfg: TrainConfig, world: int, arch: Optional[Mapping[str, Any]] = None,
                  decoder: Optional[Mapping[str, Any]] = None) -> Dict[str, Any]:
        d = cfg.to_dict()
        if arch is None or decoder is None:
            a, dec = resolve_arch(cfg.arch, cfg.decoder, cfg.input_size)
            arch, decoder = a.to_dict(), dataclasses.asdict(dec)
        d["arch"], d["decoder"], d["world_size"] = dict(arch), dict(decoder), world
        if cfg is self.cfg:
            d["batch_size"] = self.batch_size
        elif d.get("batch_size") is None:
            eff = cfg.effective_batch
            d["batch_size"] = eff // (cfg.accum_iter * world) if eff else TrainConfig.DEFAULT_BATCH
        return d

    def _restore(self, obj: Mapping[str, Any]) -> None:
        state = obj["stp_pretrain"]
        self.model.load_published_state_dict(obj["model"], where=str(self.resume_path))
        self.optimizer.load_state_dict(obj["optimizer"])
        if obj.get("scaler"):
            self.scaler.load_state_dict(obj["scaler"])
        self.start_step = int(state["step"])
        self.epoch_failed = int(state.get("epoch_n_failed", 0))
        rngs = state.get("rng") or []
        if len(rngs) == self.dist.world_size:
            ckio.restore_rng_state(rngs[self.dist.rank], self.device)
        elif self.dist.is_main:
            logger.warning("the checkpoint holds RNG states of %d processes, this run has %d; RNG states not "
                           "restored", len(rngs), self.dist.world_size)
        if int(state.get("steps_per_epoch", self.steps_per_epoch)) != self.steps_per_epoch and self.dist.is_main:
            logger.warning("the epoch length changed (%s -> %s steps; different data?): the data position is "
                           "re-derived from the global step", state.get("steps_per_epoch"), self.steps_per_epoch)
        if self.dist.is_main:
            logger.info("resumed from %s at step %d (epoch %d, step %d of %d in the epoch)", self.resume_path,
                        self.start_step, self.start_step // self.steps_per_epoch,
                        self.start_step % self.steps_per_epoch, self.steps_per_epoch)

    # ------------------------------------------------------------------ run directory and logs
    def _open_run_dir(self) -> None:
        run = self.run_dir
        if run.exists() and not run.is_dir():
            raise ConfigError(f"--out {run} exists and is not a directory")
        if not self.cfg.resume and run.is_dir() and (ckio.list_checkpoints(run) or (run / ckio.LAST_NAME).exists()):
            raise ConfigError(f"--out {run} already holds checkpoints of a run; continue it with --resume {run} or "
                              "choose a new directory")
        run.mkdir(parents=True, exist_ok=True)
        removed = remove_stale_temp_files(run)
        if removed:
            logger.info("removed %d temp file(s) left by an interrupted save", len(removed))
        cfg_record = {**self.cfg.to_dict(), "resolved": self._meta_common()}
        atomic_write_bytes(run / RUN_CONFIG_NAME, (json.dumps(cfg_record, indent=2) + "\n").encode())
        log = run / LOG_NAME
        if self.cfg.resume and log.exists():  # drop what a killed run logged after its last checkpoint
            kept = []
            for line in log.read_text().splitlines():
                try:
                    rec = json.loads(line)
                except json.JSONDecodeError:
                    continue  # a line cut short by the kill
                if int(rec.get("step", 0)) <= self.start_step:
                    kept.append(line)
            atomic_write_bytes(log, ("\n".join(kept) + "\n").encode() if kept else b"")
        elif not self.cfg.resume and log.exists():
            log.unlink()
        self._log_fh = open(log, "a", encoding="utf-8")
        want_tb = self.cfg.tensorboard
        if want_tb is not False:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:
                if want_tb:
                    raise ConfigError("--tensorboard needs the tensorboard package: pip install tensorboard") from None
            else:
                self._tb = SummaryWriter(str(run / "tensorboard"), purge_step=self.start_step + 1)

    def _meta_common(self) -> Dict[str, Any]:
        return {"arch": self.arch.to_dict(), "decoder": dataclasses.asdict(self.decoder),
                "world_size": self.dist.world_size, "batch_size": self.batch_size,
                "effective_batch": self.effective_batch, "lr": self.peak_lr,
                "steps_per_epoch": self.steps_per_epoch, "total_steps": self.total_steps,
                "model_options": {**self._model_options(), "loss_weights": list(self.cfg.loss_weights)}}

    def _write_log(self, record: Dict[str, Any]) -> None:
        if self._log_fh is not None:
            self._log_fh.write(json.dumps(record) + "\n")
            self._log_fh.flush()
        if self._tb is not None and "loss" in record:
            for k in ("loss", "loss_current", "loss_future", "lr", "pairs_per_s"):
                if record.get(k) is not None:
                    self._tb.add_scalar(f"train/{k}", record[k], record["step"])

    # ------------------------------------------------------------------ one step
    def autocast(self) -> Any:
        p = self.cfg.precision
        if p == "fp32":
            return contextlib.nullcontext()
        return torch.autocast(device_type=self.device.type, dtype=torch.bfloat16 if p == "bf16" else torch.float16)

    def positions(self, step_in_epoch: int, micro: int, n: int) -> List[int]:
        """Global positions in the epoch's order of the ``n`` samples of micro-batch ``micro``.

        The distributed sampler gives process ``r`` the samples ``r, r + W, r + 2W, ...``.
        """
        first = (step_in_epoch * self.cfg.accum_iter + micro) * self.batch_size
        w, r = self.dist.world_size, self.dist.rank
        return [(first + j) * w + r for j in range(n)]

    def accumulate(self, micro_batches: Sequence[Mapping[str, Any]], epoch: int,
                   step_in_epoch: int) -> torch.Tensor:
        """Forward + backward of one optimizer step's micro-batches; gradients are left in ``.grad``.

        Each micro-batch loss is divided by the number of micro-batches (MAE's convention), and
        under DDP the gradients are all-reduced only after the last one. Returns the summed
        local ``[loss, loss_current, loss_future, n_failed]`` (no host sync).
        """
        k = len(micro_batches)
        sums = torch.zeros(4, device=self.device)
        for j, batch in enumerate(micro_batches):
            cur = batch["current"].to(self.device, non_blocking=True)
            fut = batch["future"].to(self.device, non_blocking=True)
            nc, nf = mask_noise(self.cfg.seed, epoch, self.positions(step_in_epoch, j, cur.shape[0]),
                                self.num_patches, self.device)
            sync = j == k - 1 or not self.dist.distributed
            with (contextlib.nullcontext() if sync else self.net.no_sync()):  # type: ignore[operator]
                with self.autocast():
                    out = self.net(cur, fut, noise_current=nc, noise_future=nf)
                loss = out.loss.float() / k
                self.scaler.scale(loss).backward()
            sums += torch.stack([out.loss.detach().float(), out.loss_current.detach().float(),
                                 out.loss_future.detach().float(),
                                 torch.as_tensor(batch["n_failed"]).sum().to(self.device, torch.float32)])
        sums[:3] /= k
        return sums

    def train_step(self, micro_batches: Sequence[Mapping[str, Any]], step: int) -> Dict[str, float]:
        """One optimizer step at global step ``step`` (0-based): lr, forward/backward, clip, AdamW."""
        cfg = self.cfg
        epoch, k = divmod(step, self.steps_per_epoch)
        lr = cosine_lr(step / self.steps_per_epoch, cfg.epochs, cfg.warmup_epochs, self.peak_lr, cfg.min_lr)
        set_lr(self.optimizer, lr)
        sums = self.accumulate(micro_batches, epoch, k)
        if cfg.clip_grad is not None:
            self.scaler.unscale_(self.optimizer)
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), cfg.clip_grad)
        self.scaler.step(self.optimizer)
        self.scaler.update()
        self.optimizer.zero_grad(set_to_none=True)
        sums = _all_reduce(sums, self.dist)
        loss, lc, lf, failed = sums.tolist()
        w = self.dist.world_size
        loss, lc, lf = loss / w, lc / w, lf / w
        if not math.isfinite(loss):
            raise FloatingPointError(f"the loss is {loss} at step {step + 1}; lower --blr, add --clip-grad 1.0, or "
                                     "use --precision fp32")
        return {"loss": loss, "loss_current": lc, "loss_future": lf, "lr": lr, "n_failed": int(failed)}

    # ------------------------------------------------------------------ checkpoints
    def save(self, step: int) -> Optional[Path]:
        """Write ``checkpoint-<step>.pth`` (and point ``last.pth`` at it) on rank 0; every rank must call it."""
        rng = ckio.capture_rng_state(self.device)
        rngs = [rng]
        if self.dist.distributed:
            import torch.distributed as dist

            rngs = [None] * self.dist.world_size  # type: ignore[list-item]
            dist.all_gather_object(rngs, {k: (v.cpu() if isinstance(v, torch.Tensor) else v) for k, v in rng.items()})
        if not self.dist.is_main:
            return None
        cfg = self.cfg
        epoch, k = divmod(step, self.steps_per_epoch)
        args = {**cfg.to_dict(), "resume": None, "world_size": self.dist.world_size,
                "effective_batch": cfg.effective_batch}
        obj = {
            "model": {n: t.detach().to("cpu", copy=True) for n, t in self.model.published_state_dict().items()},
            "optimizer": self.optimizer.state_dict(),
            "scaler": self.scaler.state_dict(),
            "epoch": int(epoch),
            "args": args,
            "embed_dim": self.arch.embed_dim, "depth": self.arch.depth, "num_heads": self.arch.num_heads,
            "patch_size": self.arch.patch_size,
            "stp_pretrain": {
                "format_version": ckio.FORMAT_VERSION, "step": int(step), "epoch": int(epoch),
                "step_in_epoch": int(k), "samples_seen": int(step * self.effective_batch),
                "epoch_n_failed": int(self.epoch_failed), "rng": rngs, **self._meta_common(),
            },
        }
        path = ckio.atomic_torch_save(obj, self.run_dir / ckio.checkpoint_name(step))
        ckio.atomic_link(path, self.run_dir / ckio.LAST_NAME)
        ckio.prune_checkpoints(self.run_dir, cfg.keep_last)
        self.last_checkpoint = path
        return path

    # ------------------------------------------------------------------ the loop
    def fit(self) -> Dict[str, Any]:
        """Train until ``epochs`` (or ``max_steps``) and return a summary dict."""
        self.setup()
        try:
            return self._loop()
        finally:
            self.close()

    def _loop(self) -> Dict[str, Any]:
        cfg, d = self.cfg, self.dist
        spe, accum = self.steps_per_epoch, cfg.accum_iter
        stop = min(self.total_steps, cfg.max_steps) if cfg.max_steps else self.total_steps
        step = self.start_step
        t_start = time.perf_counter()
        if d.is_main:
            logger.info("training %s on %d clips: %d steps/epoch x %d epochs, effective batch %d (%d x %d x %d), "
                        "peak lr %.3g, %s, %s", self.cfg.arch, len(self.dataset), spe, cfg.epochs,
                        self.effective_batch, self.batch_size, accum, d.world_size, self.peak_lr, cfg.precision,
                        self.device)
        from tqdm.auto import tqdm

        bar = tqdm(total=stop, initial=min(step, stop), desc="stp-pretrain", unit="step", dynamic_ncols=True,
                   disable=not (d.is_main and cfg.progress))
        window_t, window_steps, window_failed = time.perf_counter(), 0, 0
        window_sums = np.zeros(3)
        done_pairs = 0
        try:
            while step < stop:
                epoch, k0 = divmod(step, spe)
                self.sampler.set_epoch(epoch)
                self.dataset.set_epoch(epoch)
                self.sampler.set_start(k0 * accum * self.batch_size)
                if k0 == 0:
                    self.epoch_failed = 0
                it = iter(self.loader)
                for k in range(k0, spe):
                    micro = [next(it) for _ in range(accum)]
                    m = self.train_step(micro, step)
                    step += 1
                    done_pairs += self.effective_batch
                    self.epoch_failed += m["n_failed"]
                    window_steps += 1
                    window_failed += m["n_failed"]
                    window_sums += (m["loss"], m["loss_current"], m["loss_future"])
                    self.history.append({"step": step, **m})
                    bar.update(1)
                    if step % cfg.log_every == 0 or step == stop or k == spe - 1:
                        now = time.perf_counter()
                        avg = window_sums / window_steps
                        rec = {"step": step, "epoch": round(step / spe, 6), "lr": m["lr"], "loss": float(avg[0]),
                               "loss_current": float(avg[1]), "loss_future": float(avg[2]),
                               "pairs_per_s": round(window_steps * self.effective_batch / max(now - window_t, 1e-9), 3),
                               "n_failed": int(window_failed)}
                        if d.is_main:
                            self._write_log(rec)
                            bar.set_postfix(loss=f"{rec['loss']:.4f}", lr=f"{m['lr']:.2e}")
                        window_t, window_steps, window_failed = now, 0, 0
                        window_sums[:] = 0
                    if step % cfg.save_every == 0 or step == stop:
                        self.save(step)
                    if step >= stop:
                        break
                del it
                if step % spe == 0:
                    self._end_epoch(step // spe - 1, step)
        finally:
            bar.close()
        elapsed = time.perf_counter() - t_start
        if self.last_checkpoint is None and d.is_main and self.start_step >= stop:
            logger.info("nothing to do: the run is already at step %d (stop at %d)", self.start_step, stop)
        return {
            "run_dir": str(self.run_dir), "start_step": self.start_step, "steps": step, "stop_step": stop,
            "total_steps": self.total_steps, "steps_per_epoch": spe, "epoch": step / spe,
            "effective_batch": self.effective_batch, "peak_lr": self.peak_lr,
            "loss": self.history[-1]["loss"] if self.history else None,
            "history": self.history, "elapsed_s": elapsed,
            "pairs_per_s": done_pairs / elapsed if elapsed > 0 and done_pairs else None,
            "last_checkpoint": str(self.run_dir / ckio.LAST_NAME) if (self.run_dir / ckio.LAST_NAME).exists() else None,
            "log": str(self.run_dir / LOG_NAME), "world_size": d.world_size,
        }

    def _end_epoch(self, epoch: int, step: int) -> None:
        """Report the epoch's unreadable-item count (already summed over processes)."""
        if not self.dist.is_main:
            return
        rec = {"event": "epoch_end", "epoch": epoch, "step": step, "n_failed": int(self.epoch_failed)}
        self._write_log(rec)
        if self.epoch_failed:
            logger.warning("epoch %d: %d unreadable item(s) were skipped and replaced (see the warnings above)",
                           epoch, self.epoch_failed)
        else:
            logger.info("epoch %d done (step %d): no unreadable items", epoch, step)

    def close(self) -> None:
        if self._log_fh is not None:
            self._log_fh.close()
            self._log_fh = None
        if self._tb is not None:
            self._tb.close()
            self._tb = None
        if self.dist.initialized_here:
            import torch.distributed as dist

            if dist.is_initialized():
                # Every rank reaches this point before any tears gloo down: a rank that
                # destroys its group while a peer still talks to it aborts the peer.
                try:
                    dist.barrier()
                finally:
                    dist.destroy_process_group()
            self.dist.initialized_here = False


def train(cfg: TrainConfig) -> Dict[str, Any]:
    """Run STP (post-)pre-training as configured; returns a summary (steps, losses, paths, speed)."""
    return Trainer(cfg).fit()
