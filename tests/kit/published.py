"""Independent builders of checkpoints in the exact *published* STP layout.

This module is part of the project's independent test kit: it never imports
``stp_hub``.  Everything here is written from ``tests/data/stp-checkpoint-layout.json``
(the description of the published weight files) and the STP paper, so the library
can be judged against it.

What it provides

* :func:`sincos_table` -- the fixed 2-D sin-cos position table, written literally
  from the spec formula in float64 numpy, cast to float32.
* :func:`layout_shapes` -- the ordered ``key -> shape`` layout (``"full"``: encoder +
  both decoders, 434 tensors; ``"encoder"``: 150 tensors).  With the default
  arguments it is the spec's layout key for key; other arguments give the same naming
  scheme with scaled shapes (tiny models for fast tests, see :data:`TINY`).
* :func:`random_state_dict` -- random float32 tensors in that layout, with the exact
  sin-cos tables in ``pos_embed`` / ``decoder_pos_embed`` (as a real checkpoint has).
* Writers for every published container: :func:`write_training_checkpoint`
  (``lang_0.95_aug0.8_no_lang.pth``), :func:`write_full_pth` (``stp_vitb.pth``),
  :func:`write_encoder_pth` (``stp_vitb_encoder.pth``), plus
  :func:`write_bare_state_dict` and :func:`write_safetensors`, and
  :func:`write_all_containers` to write them all into a folder.
* :func:`encoder_keys` -- filter a state dict to its encoder tensors.
"""

from __future__ import annotations

import argparse
import json
import math
import re
from collections import OrderedDict
from pathlib import Path
from typing import Dict, Mapping, Tuple, Union

import numpy as np
import torch

__all__ = [
    "SPEC_PATH",
    "TINY",
    "VITB",
    "FILE_NAMES",
    "load_spec",
    "sincos_table",
    "layout_shapes",
    "count_params",
    "random_state_dict",
    "encoder_keys",
    "decoder_keys",
    "is_encoder_key",
    "arch_of",
    "training_args_namespace",
    "write_training_checkpoint",
    "write_full_pth",
    "write_encoder_pth",
    "write_bare_state_dict",
    "write_safetensors",
    "write_all_containers",
    "ContainersOnDemand",
]

#: Where the published-layout description lives.
SPEC_PATH = Path(__file__).resolve().parents[1] / "data" / "stp-checkpoint-layout.json"

#: Published ViT-B/16 architecture (spec ``architecture``).  ``num_heads`` and
#: ``dec_heads`` do not change any shape; they are here so one dict can be splatted
#: into both :func:`layout_shapes` / :func:`random_state_dict` and the reference
#: forward functions (``num_heads=``, ``dec_heads=``).
VITB = dict(
    embed_dim=768, depth=12, num_heads=12, patch=16, img=224, dec_dim=512, dec_depth=8, dec_heads=16, mlp_ratio=4
)

#: A tiny architecture with the same naming scheme, for fast tests.  It keeps the
#: 224 px / 16 px geometry, i.e. 196 patches, so masking counts (49 / 9) are the
#: published ones.
TINY = dict(embed_dim=64, depth=2, num_heads=4, patch=16, img=224, dec_dim=32, dec_depth=2, dec_heads=4, mlp_ratio=4)

#: Published file names in the hub repo (spec ``files``).
FILE_NAMES = {
    "full": "stp_vitb.pth",
    "encoder": "stp_vitb_encoder.pth",
    "training": "lang_0.95_aug0.8_no_lang.pth",
    "config": "config.json",
}

StateDict = Dict[str, torch.Tensor]
PathLike = Union[str, Path]


def load_spec() -> dict:
    """Return the parsed ``tests/data/stp-checkpoint-layout.json``."""
    with open(SPEC_PATH, "r", encoding="utf-8") as fh:
        return json.load(fh)


# ---------------------------------------------------------------------------
# sin-cos position table
# ---------------------------------------------------------------------------


def sincos_table(grid_h: int, grid_w: int, dim: int) -> np.ndarray:
    """Fixed 2-D sin-cos position table, written literally from the spec.

    Spec (``architecture.encoder.pos_embed``): for a grid of ``Hp x Wp`` patches and
    width ``d``: row 0 ([CLS]) is zeros; row ``1 + i*Wp + j`` (patch at grid row
    ``i``, column ``j``) is ``concat(E(j), E(i))`` where
    ``E(p) = concat(sin(p*w_k), cos(p*w_k))`` for ``k = 0..d/4-1`` and
    ``w_k = 1 / 10000**(k / (d/4))``; computed in float64, then cast to float32.
    The column index comes first.

    Returns an array of shape ``(1 + grid_h*grid_w, dim)``, dtype float32.
    """
    grid_h, grid_w, dim = int(grid_h), int(grid_w), int(dim)
    if dim % 4 != 0:
        raise ValueError(f"sin-cos width must be a multiple of 4, got {dim}")
    if grid_h < 1 or grid_w < 1:
        raise ValueError(f"grid must be at least 1x1, got {grid_h}x{grid_w}")
    quarter = dim // 4
    w = np.array([1.0 / 10000.0 ** (k / quarter) for k in range(quarter)], dtype=np.float64)

    def E(p: int) -> np.ndarray:  # noqa: N802  (spec's name)
        return np.concatenate([np.sin(float(p) * w), np.cos(float(p) * w)])

    table = np.zeros((1 + grid_h * grid_w, dim), dtype=np.float64)
    for i in range(grid_h):
        e_i = E(i)
        for j in range(grid_w):
            table[1 + i * grid_w + j] = np.concatenate([E(j), e_i])
    return table.astype(np.float32)


# ---------------------------------------------------------------------------
# Layout
# ---------------------------------------------------------------------------


def _grid(img, patch) -> Tuple[int, int]:
    if isinstance(img, (tuple, list)):
        h, w = int(img[0]), int(img[1])
    else:
        h = w = int(img)
    if h % patch or w % patch:
        raise ValueError(f"image size {h}x{w} is not a multiple of the patch size {patch}")
    return h // patch, w // patch


def _norm2_mlp(s: "OrderedDict[str, Tuple[int, ...]]", p: str, d: int, h: int) -> None:
    s[p + "norm2.weight"] = (d,)
    s[p + "norm2.bias"] = (d,)
    s[p + "mlp.fc1.weight"] = (h, d)
    s[p + "mlp.fc1.bias"] = (h,)
    s[p + "mlp.fc2.weight"] = (d, h)
    s[p + "mlp.fc2.bias"] = (d,)


def _vit_block(s: "OrderedDict[str, Tuple[int, ...]]", p: str, d: int, h: int) -> None:
    """A pre-norm block's keys in the spec's order: norm1, attn (fused qkv), norm2, mlp."""
    s[p + "norm1.weight"] = (d,)
    s[p + "norm1.bias"] = (d,)
    s[p + "attn.qkv.weight"] = (3 * d, d)
    s[p + "attn.qkv.bias"] = (3 * d,)
    s[p + "attn.proj.weight"] = (d, d)
    s[p + "attn.proj.bias"] = (d,)
    _norm2_mlp(s, p, d, h)


def layout_shapes(
    kind: str = "full",
    *,
    embed_dim: int = 768,
    depth: int = 12,
    num_heads: int = 12,
    patch: int = 16,
    img=224,
    dec_dim: int = 512,
    dec_depth: int = 8,
    mlp_ratio: int = 4,
    dec_heads: int = 16,
    in_chans: int = 3,
) -> "OrderedDict[str, Tuple[int, ...]]":
    """Ordered ``key -> shape`` of the published layout.

    ``kind="full"`` is ``stp_vitb.pth``'s ``model`` (encoder + spatial decoder
    ``decoder_*_1`` + temporal decoder ``decoder_*_2`` + shared ``mask_token``,
    ``decoder_pos_embed``, ``decoder_norm``); ``kind="encoder"`` is
    ``stp_vitb_encoder.pth``'s ``model``.  Key order is the spec's order.

    With the defaults this equals ``spec["layouts"][kind]`` key for key and shape
    for shape (434 / 150 tensors).  ``num_heads`` and ``dec_heads`` change no shape
    and are accepted only so an architecture dict (:data:`TINY`, :data:`VITB`) can
    be splatted in.  ``img`` may be an int or an ``(H, W)`` pair.
    """
    if kind not in ("full", "encoder"):
        raise ValueError(f"kind must be 'full' or 'encoder', got {kind!r}")
    if num_heads and embed_dim % num_heads:
        raise ValueError(f"embed_dim {embed_dim} is not divisible by num_heads {num_heads}")
    gh, gw = _grid(img, patch)
    n_tok = 1 + gh * gw
    D, Dd = int(embed_dim), int(dec_dim)
    H, Hd = int(D * mlp_ratio), int(Dd * mlp_ratio)
    s: "OrderedDict[str, Tuple[int, ...]]" = OrderedDict()
    s["cls_token"] = (1, 1, D)
    s["pos_embed"] = (1, n_tok, D)
    s["patch_embed.proj.weight"] = (D, in_chans, patch, patch)
    s["patch_embed.proj.bias"] = (D,)
    for b in range(depth):
        _vit_block(s, f"blocks.{b}.", D, H)
    s["norm.weight"] = (D,)
    s["norm.bias"] = (D,)
    if kind == "encoder":
        return s

    s["decoder_embed_1.weight"] = (Dd, D)
    s["decoder_embed_1.bias"] = (Dd,)
    s["decoder_embed_2.weight"] = (Dd, D)
    s["decoder_embed_2.bias"] = (Dd,)
    s["mask_token"] = (1, 1, Dd)
    s["decoder_pos_embed"] = (1, n_tok, Dd)
    for b in range(dec_depth):
        _vit_block(s, f"decoder_blocks_1.{b}.", Dd, Hd)
    for b in range(dec_depth):
        p = f"decoder_blocks_2.{b}."
        s[p + "norm1.weight"] = (Dd,)
        s[p + "norm1.bias"] = (Dd,)
        s[p + "self_attn.qkv.weight"] = (3 * Dd, Dd)
        s[p + "self_attn.qkv.bias"] = (3 * Dd,)
        s[p + "self_attn.proj.weight"] = (Dd, Dd)
        s[p + "self_attn.proj.bias"] = (Dd,)
        s[p + "cross_attn.q.weight"] = (Dd, Dd)
        s[p + "cross_attn.q.bias"] = (Dd,)
        s[p + "cross_attn.kv.weight"] = (2 * Dd, Dd)
        s[p + "cross_attn.kv.bias"] = (2 * Dd,)
        s[p + "cross_attn.proj.weight"] = (Dd, Dd)
        s[p + "cross_attn.proj.bias"] = (Dd,)
        s[p + "query_norm.weight"] = (Dd,)
        s[p + "query_norm.bias"] = (Dd,)
        s[p + "context_norm.weight"] = (Dd,)
        s[p + "context_norm.bias"] = (Dd,)
        _norm2_mlp(s, p, Dd, Hd)
    s["decoder_norm.weight"] = (Dd,)
    s["decoder_norm.bias"] = (Dd,)
    pix = patch * patch * in_chans
    s["decoder_pred_1.weight"] = (pix, Dd)
    s["decoder_pred_1.bias"] = (pix,)
    s["decoder_pred_2.weight"] = (pix, Dd)
    s["decoder_pred_2.bias"] = (pix,)
    return s


def count_params(shapes_or_sd) -> int:
    """Total element count of a ``key -> shape`` mapping or of a state dict."""
    total = 0
    for v in shapes_or_sd.values():
        total += v.numel() if isinstance(v, torch.Tensor) else int(np.prod(v))
    return total


_ENCODER_KEY = re.compile(r"^(cls_token|pos_embed|patch_embed\..*|blocks\.\d+\..*|norm\.(weight|bias))$")


def is_encoder_key(key: str) -> bool:
    """True for the keys of the published ``encoder`` layout (no decoder, no mask token)."""
    return _ENCODER_KEY.match(key) is not None


def encoder_keys(sd: Mapping[str, torch.Tensor]) -> "OrderedDict[str, torch.Tensor]":
    """The encoder part of a full-layout state dict (150 tensors for ViT-B), in order.

    Tensors are not copied.
    """
    return OrderedDict((k, v) for k, v in sd.items() if is_encoder_key(k))


def decoder_keys(sd: Mapping[str, torch.Tensor]) -> "OrderedDict[str, torch.Tensor]":
    """Everything :func:`encoder_keys` drops (decoders, ``mask_token``, ``decoder_*``)."""
    return OrderedDict((k, v) for k, v in sd.items() if not is_encoder_key(k))


def arch_of(sd: Mapping[str, torch.Tensor]) -> dict:
    """Infer ``embed_dim``, ``depth``, ``patch``, grid and (if present) decoder sizes.

    Head counts are not recoverable from weights and are not returned.
    """
    D = sd["cls_token"].shape[-1]
    patch = sd["patch_embed.proj.weight"].shape[-1]
    depth = 1 + max(int(k.split(".")[1]) for k in sd if k.startswith("blocks."))
    out = dict(embed_dim=int(D), depth=int(depth), patch=int(patch), num_patches=int(sd["pos_embed"].shape[1] - 1))
    if "decoder_pos_embed" in sd:
        out["dec_dim"] = int(sd["decoder_pos_embed"].shape[-1])
        out["dec_depth"] = 1 + max(int(k.split(".")[1]) for k in sd if k.startswith("decoder_blocks_1."))
    return out


# ---------------------------------------------------------------------------
# Random values
# ---------------------------------------------------------------------------


def random_state_dict(kind: str = "full", seed: int = 0, **arch) -> "OrderedDict[str, torch.Tensor]":
    """Random float32 tensors in the published layout (see :func:`layout_shapes`).

    Values: matrices / conv kernels / tokens ``~ N(0, 0.02)``; biases ``~ N(0, 0.02)``;
    LayerNorm weights ``~ 1 + N(0, 0.1)``, LayerNorm biases ``~ N(0, 0.02)``.  This keeps
    activations finite and non-trivial through all blocks.  ``pos_embed`` and
    ``decoder_pos_embed`` are the exact sin-cos tables for the layout's grid (as in
    a real checkpoint, where they are fixed, not learned).  ``cls_token`` and
    ``mask_token`` are random.

    Deterministic for a given ``seed`` and architecture.  ``img`` may be an int or
    ``(H, W)``; the tables follow that grid.
    """
    shapes = layout_shapes(kind, **arch)
    patch = arch.get("patch", 16)
    gh, gw = _grid(arch.get("img", 224), patch)
    gen = torch.Generator().manual_seed(int(seed))
    out: "OrderedDict[str, torch.Tensor]" = OrderedDict()
    for key, shape in shapes.items():
        if key in ("pos_embed", "decoder_pos_embed"):
            t = torch.from_numpy(sincos_table(gh, gw, shape[-1])).unsqueeze(0)
        elif _is_norm_weight(key):
            t = 1.0 + 0.1 * torch.randn(shape, generator=gen, dtype=torch.float32)
        else:
            t = 0.02 * torch.randn(shape, generator=gen, dtype=torch.float32)
        out[key] = t.contiguous()
    return out


_NORM_NAMES = ("norm1", "norm2", "norm", "decoder_norm", "query_norm", "context_norm")


def _is_norm_weight(key: str) -> bool:
    parts = key.split(".")
    return parts[-1] == "weight" and len(parts) >= 2 and parts[-2] in _NORM_NAMES


# ---------------------------------------------------------------------------
# Containers
# ---------------------------------------------------------------------------


def training_args_namespace(**overrides) -> argparse.Namespace:
    """Plausible MAE-style pre-training arguments, as an ``argparse.Namespace``.

    The effective batch is ``batch_size * accum_iter * world_size = 64 * 1 * 64 = 4096``
    and ``lr = blr * 4096 / 256`` (spec ``architecture.pretraining.recipe``).
    """
    args = dict(
        batch_size=64,
        epochs=50,
        accum_iter=1,
        model="stp_vitb",
        input_size=224,
        mask_ratio=0.75,
        future_mask_ratio=0.95,
        norm_pix_loss=True,
        weight_decay=0.05,
        lr=1.5e-4 * 4096 / 256,
        blr=1.5e-4,
        min_lr=0.0,
        warmup_epochs=5,
        betas=[0.9, 0.95],
        interval=16,
        crop_scale=[0.8, 1.0],
        use_lang=False,
        loss_weight_future=1.0,
        data_path="/data/egoclip/frames",
        csv_path="/data/egoclip/egoclip.csv",
        output_dir="./output/lang_0.95_aug0.8_no_lang",
        log_dir="./output/lang_0.95_aug0.8_no_lang",
        device="cuda",
        seed=0,
        resume="",
        start_epoch=0,
        num_workers=10,
        pin_mem=True,
        world_size=64,
        local_rank=-1,
        dist_on_itp=False,
        dist_url="env://",
        distributed=True,
        rank=0,
        gpu=0,
        dist_backend="nccl",
    )
    args.update(overrides)
    return argparse.Namespace(**args)


def _cosine_lr(ns: argparse.Namespace, epoch: float) -> float:
    """MAE's per-iteration schedule: linear warmup, then half-cycle cosine to ``min_lr``."""
    if epoch < ns.warmup_epochs:
        return ns.lr * epoch / ns.warmup_epochs
    t = (epoch - ns.warmup_epochs) / (ns.epochs - ns.warmup_epochs)
    return ns.min_lr + (ns.lr - ns.min_lr) * 0.5 * (1.0 + math.cos(math.pi * t))


def _check_full(sd: Mapping[str, torch.Tensor]) -> None:
    if "decoder_pos_embed" not in sd or "mask_token" not in sd:
        raise ValueError(
            "this container holds the 'full' layout (encoder + decoders); build it with random_state_dict('full', ...)"
        )


def _adamw_state_dict(sd: Mapping[str, torch.Tensor], *, step: float, lr: float, seed: int = 1) -> dict:
    """A genuine ``torch.optim.AdamW.state_dict()`` for the trainable tensors of ``sd``.

    Like MAE's ``param_groups_weight_decay``: the fixed tables (``pos_embed``,
    ``decoder_pos_embed``, ``requires_grad=False``) are not optimised; 1-D tensors and
    biases go in a no-decay group (index 0), the rest in a decay group (0.05).
    """
    no_decay, decay = [], []
    for k, v in sd.items():
        if k in ("pos_embed", "decoder_pos_embed"):
            continue
        (no_decay if (v.ndim <= 1 or k.endswith(".bias")) else decay).append(v)
    # Fresh leaf tensors as stand-ins, so the caller's tensors are untouched.
    nd = [torch.empty(0) for _ in no_decay]
    dd = [torch.empty(0) for _ in decay]
    opt = torch.optim.AdamW(
        [{"params": nd, "weight_decay": 0.0, "lr_scale": 1.0}, {"params": dd, "weight_decay": 0.05, "lr_scale": 1.0}],
        lr=lr,
        betas=(0.9, 0.95),
        eps=1e-8,
        weight_decay=0.05,
    )
    gen = torch.Generator().manual_seed(int(seed))
    for stand_in, real in zip(nd + dd, no_decay + decay):
        g = 1e-3 * torch.randn(real.shape, generator=gen, dtype=torch.float32)
        opt.state[stand_in] = {
            "step": torch.tensor(float(step)),
            "exp_avg": g,
            "exp_avg_sq": g * g + 1e-10,
        }
    return opt.state_dict()


def write_training_checkpoint(
    path: PathLike, sd: Mapping[str, torch.Tensor], *, epoch: int = 49, iters_per_epoch: int = 250
) -> Path:
    """Write the original training checkpoint (``lang_0.95_aug0.8_no_lang.pth``).

    Container (spec ``files``): ``{'model': full layout, 'optimizer': AdamW state
    dict, 'epoch': 49, 'scaler': AMP GradScaler state, 'args': argparse.Namespace}``.
    Because of the Namespace, ``torch.load(weights_only=True)`` refuses it unless
    ``argparse.Namespace`` is allow-listed -- just like the real file.
    """
    _check_full(sd)
    path = Path(path)
    ns = training_args_namespace()
    ckpt = {
        "model": OrderedDict(sd),
        "optimizer": _adamw_state_dict(
            sd, step=float((epoch + 1) * iters_per_epoch), lr=_cosine_lr(ns, epoch + 1 - 1.0 / iters_per_epoch)
        ),
        "epoch": int(epoch),
        "scaler": {
            "scale": 65536.0,
            "growth_factor": 2.0,
            "backoff_factor": 0.5,
            "growth_interval": 2000,
            "_growth_tracker": 0,
        },
        "args": ns,
    }
    torch.save(ckpt, path)
    return path


def write_full_pth(path: PathLike, sd: Mapping[str, torch.Tensor], *, epoch: int = 49) -> Path:
    """Write ``stp_vitb.pth``: ``{'model': full layout, 'epoch': 49, 'args': dict, 'note': str}``."""
    _check_full(sd)
    path = Path(path)
    args = vars(training_args_namespace()).copy()
    ckpt = {
        "model": OrderedDict(sd),
        "epoch": int(epoch),
        "args": args,
        "note": "STP ViT-B/16 encoder + spatial and temporal decoders; optimizer state stripped "
        "from lang_0.95_aug0.8_no_lang.pth",
    }
    torch.save(ckpt, path)
    return path


def write_encoder_pth(
    path: PathLike,
    sd: Mapping[str, torch.Tensor],
    *,
    num_heads: int | None = None,
    source_epoch: int = 49,
    arch: str = "stp_vitb",
) -> Path:
    """Write ``stp_vitb_encoder.pth``.

    Container: ``{'model': encoder layout (150 tensors), 'embed_dim', 'patch_size',
    'depth', 'num_heads', 'source_epoch': 49, 'arch': 'stp_vitb'}``.  ``sd`` may be a
    full or an encoder state dict (decoder keys are dropped).  ``embed_dim``,
    ``patch_size`` and ``depth`` are read from the tensors; ``num_heads`` cannot be,
    so it defaults to 12 for width 768 and ``embed_dim // 16`` otherwise (4 for
    :data:`TINY`); pass it explicitly for other archs.
    """
    enc = encoder_keys(sd)
    info = arch_of(enc)
    if num_heads is None:
        num_heads = 12 if info["embed_dim"] == 768 else max(1, info["embed_dim"] // 16)
    path = Path(path)
    ckpt = {
        "model": enc,
        "embed_dim": info["embed_dim"],
        "patch_size": info["patch"],
        "depth": info["depth"],
        "num_heads": int(num_heads),
        "source_epoch": int(source_epoch),
        "arch": arch,
    }
    torch.save(ckpt, path)
    return path


def write_bare_state_dict(path: PathLike, sd: Mapping[str, torch.Tensor]) -> Path:
    """``torch.save`` of the state dict itself (no container dict)."""
    path = Path(path)
    torch.save(OrderedDict(sd), path)
    return path


def write_safetensors(path: PathLike, sd: Mapping[str, torch.Tensor], metadata: Dict[str, str] | None = None) -> Path:
    """``safetensors.torch.save_file`` of the state dict (tensors made contiguous)."""
    from safetensors.torch import save_file

    path = Path(path)
    save_file({k: v.contiguous() for k, v in sd.items()}, str(path), metadata=metadata)
    return path


def _container_writers(folder: Path, sd: Mapping[str, torch.Tensor], num_heads: int | None):
    """``name -> (path, write)`` for every container; ``write()`` writes that one file."""
    enc = encoder_keys(sd)
    return {
        "training": (folder / FILE_NAMES["training"], lambda p: write_training_checkpoint(p, sd)),
        "full": (folder / FILE_NAMES["full"], lambda p: write_full_pth(p, sd)),
        "encoder": (folder / FILE_NAMES["encoder"], lambda p: write_encoder_pth(p, sd, num_heads=num_heads)),
        "bare_full": (folder / "bare_full.pth", lambda p: write_bare_state_dict(p, sd)),
        "bare_encoder": (folder / "bare_encoder.pth", lambda p: write_bare_state_dict(p, enc)),
        "safetensors_full": (folder / "full.safetensors", lambda p: write_safetensors(p, sd)),
        "safetensors_encoder": (folder / "encoder.safetensors", lambda p: write_safetensors(p, enc)),
    }


def write_all_containers(
    folder: PathLike, sd: Mapping[str, torch.Tensor], *, num_heads: int | None = None
) -> Dict[str, Path]:
    """Write ``sd`` (full layout) in every container into ``folder``.

    Returns ``{'training', 'full', 'encoder', 'bare_full', 'bare_encoder',
    'safetensors_full', 'safetensors_encoder'} -> path``; the first three use the
    published file names.
    """
    _check_full(sd)
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    return {name: write(path) for name, (path, write) in _container_writers(folder, sd, num_heads).items()}


class ContainersOnDemand(Mapping):
    """The mapping :func:`write_all_containers` returns, but each file is written on first access.

    Full-size ViT-B containers take 4.3 GB together (the training checkpoint alone
    1.7 GB); a test run that needs only the encoder file should not pay for the rest.
    """

    def __init__(self, folder: PathLike, sd: Mapping[str, torch.Tensor], *, num_heads: int | None = None):
        _check_full(sd)
        self._folder = Path(folder)
        self._writers = _container_writers(self._folder, sd, num_heads)
        self._written: Dict[str, Path] = {}

    def __getitem__(self, name: str) -> Path:
        if name not in self._written:
            path, write = self._writers[name]
            self._folder.mkdir(parents=True, exist_ok=True)
            self._written[name] = write(path)
        return self._written[name]

    def release(self, name: str) -> None:
        """Delete the file of ``name`` (if written); a later access writes it again."""
        path = self._written.pop(name, None)
        if path is not None:
            path.unlink(missing_ok=True)

    def __iter__(self):
        return iter(self._writers)

    def __len__(self) -> int:
        return len(self._writers)
