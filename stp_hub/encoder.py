"""The frozen STP encoder: a timm-layout ``VisionTransformer`` with STP's fixed sin-cos table.

The ViT is :mod:`stp_hub.vit` (timm's module tree and keys, without timm's 1.5 s import).
STP never learns its position table, so instead of timm's bicubic resampling of a learned
``pos_embed`` the exact table is regenerated for any grid (224 -> 14x14, 240x320 -> 15x20).
The module is frozen by default and stays in eval mode when a parent policy calls
``.train()``, because a frozen encoder is how the paper evaluates it.
"""

from __future__ import annotations

import itertools
import os
import sys
import warnings
from contextlib import contextmanager, nullcontext as _nullcontext
from functools import partial
from pathlib import Path
from typing import Any, Callable, Dict, Iterable, Iterator, Mapping, Optional, Tuple, Union

import torch
import torch.nn.functional as F
from huggingface_hub import ModelHubMixin
from torch import nn

from .layout import encoder_layout, sincos_pos_table
from .registry import ArchConfig, DataConfig
from .vit import Attention, Block, Mlp, VisionTransformer

DTypeLike = Union[str, torch.dtype, None]

_DTYPE_ALIASES: Dict[str, torch.dtype] = {
    "fp32": torch.float32, "float32": torch.float32, "float": torch.float32,
    "bf16": torch.bfloat16, "bfloat16": torch.bfloat16,
    "fp16": torch.float16, "float16": torch.float16, "half": torch.float16,
}


def resolve_dtype(dtype: DTypeLike) -> Optional[torch.dtype]:
    """Accept ``torch.bfloat16`` or the strings ``"bf16"``, ``"fp16"``, ``"fp32"``."""
    if dtype is None or isinstance(dtype, torch.dtype):
        if dtype is not None and dtype not in _DTYPE_ALIASES.values():
            raise ValueError(f"dtype must be float32, bfloat16 or float16, got {dtype}")
        return dtype
    try:
        return _DTYPE_ALIASES[str(dtype).lower().replace("torch.", "")]
    except KeyError:
        raise ValueError(f"unknown dtype {dtype!r}: use 'fp32', 'bf16' or 'fp16' (or a torch dtype)") from None


def _tracing() -> bool:
    """True under torch.compile / torch.export / ONNX export / jit tracing: no eager-only tricks there."""
    compiler = getattr(torch, "compiler", None)
    if compiler is not None and (compiler.is_compiling() or getattr(compiler, "is_exporting", lambda: False)()):
        return True
    onnx = sys.modules.get("torch.onnx")  # not imported: certainly not exporting (and no import cost)
    return torch.jit.is_tracing() or (onnx is not None and onnx.is_in_onnx_export())


def _same_device(a: torch.device, b: torch.device) -> bool:
    """``cuda`` and ``cuda:0`` name the same device when 0 is the current one."""
    if a.type != b.type:
        return False
    if a.index is None or b.index is None:
        cur = torch.cuda.current_device() if a.type == "cuda" and torch.cuda.is_available() else 0
        return (a.index if a.index is not None else cur) == (b.index if b.index is not None else cur)
    return a.index == b.index


@contextmanager
def thread_limit(num_threads: Optional[int]) -> Iterator[None]:
    """Run a block with ``torch.set_num_threads(num_threads)``, restoring the caller's setting after.

    ``None`` leaves the process setting alone: stp_hub never changes the user's thread count
    behind their back (a control loop may pin the encoder to fewer cores than the machine has).
    Inter-op threads can only be set once per process, so they are left to the application.
    """
    if num_threads is None:
        yield
        return
    if int(num_threads) < 1:
        raise ValueError(f"num_threads must be >= 1 (or None to keep torch's setting), got {num_threads}")
    before = torch.get_num_threads()
    torch.set_num_threads(int(num_threads))
    try:
        yield
    finally:
        torch.set_num_threads(before)


#: The mixin's card, used only where stp_hub writes none (an architecture it has no card for).
_FALLBACK_CARD = """---
{{ card_data }}
---

# STP encoder (saved with stp_hub)

A ViT encoder with STP's fixed 2-D sin-cos position table. Its architecture and data config are
recorded in `config.json`. stp_hub has no card for this architecture and does not record how the
weights were trained: whoever trained them should describe it here.

```python
from stp_hub import load_stp

enc = load_stp("path/to/this/folder")  # or "hf-hub:<owner>/<repo>" once uploaded
```
"""


def _mkldnn_fused(dtype: torch.dtype) -> bool:
    """oneDNN's fused linear ops exist here (and, for bf16, the CPU has AVX-512 BF16 / AMX)."""
    if dtype not in _MKLDNN_OK:
        try:
            ok = torch.backends.mkldnn.is_available() and hasattr(torch.ops.mkldnn, "_linear_pointwise")
            if dtype == torch.bfloat16:
                ok = ok and torch.ops.mkldnn._is_mkldnn_bf16_supported()
            _MKLDNN_OK[dtype] = bool(ok) and dtype in (torch.float32, torch.bfloat16)
        except (AttributeError, RuntimeError):
            _MKLDNN_OK[dtype] = False
    return _MKLDNN_OK[dtype]


_MKLDNN_OK: Dict[torch.dtype, bool] = {}
#: Token rows per fused chunk. oneDNN's bf16 (AMX) matmuls of ViT-B run at ~1.4-1.9 TFLOP/s
#: on 2 Xeon cores for 1.5k-3k rows but drop to 0.5-1.0 TFLOP/s at 6.3k rows (batch 32, fc1/fc2);
#: fp32 gains 3-7%. So a large batch goes through the blocks 8 images (1576 rows) at a time.
FUSED_ROWS = 1600
_EPOCHS = itertools.count()


def _in_row_chunks(fn: Callable[..., torch.Tensor], x: torch.Tensor, tokens: int, *extra: Any) -> torch.Tensor:
    """``fn(x, *extra)``, on chunks of ~:data:`FUSED_ROWS` token rows when the batch is larger.

    Images are independent, so the results are the same; the CPU matmuls are fastest at
    1.5k-3k rows, and a fixed chunk keeps the shapes few (the chunk and one remainder).
    """
    step = max(1, FUSED_ROWS // tokens)
    if x.shape[0] <= step:
        return fn(x, *extra)
    return torch.cat([fn(x[i:i + step], *extra) for i in range(0, x.shape[0], step)], 0)


def _plain_block(blk: nn.Module) -> bool:
    """A stock pre-norm block in eval mode: no module swapped in for a no-op (layer scale, q/k norm,
    drop path), fused attention, exact GELU."""
    a, m = getattr(blk, "attn", None), getattr(blk, "mlp", None)
    if type(blk) is not Block or type(a) is not Attention or type(m) is not Mlp or blk.training:
        return False
    identities = (blk.ls1, blk.ls2, blk.drop_path1, blk.drop_path2, a.q_norm, a.k_norm, a.norm, m.norm)
    return (all(isinstance(i, nn.Identity) for i in identities)
            and a.fused_attn and isinstance(m.act, nn.GELU) and m.act.approximate == "none"
            and all(isinstance(n, nn.LayerNorm) for n in (blk.norm1, blk.norm2))
            and all(isinstance(lin, nn.Linear) and lin.bias is not None for lin in (a.qkv, a.proj, m.fc1, m.fc2)))


def _has_hooks(modules: Iterable[nn.Module]) -> bool:
    from torch.nn.modules import module as _m

    if getattr(_m, "_global_forward_hooks", None) or getattr(_m, "_global_forward_pre_hooks", None):
        return True
    return any(mod._forward_hooks or mod._forward_pre_hooks for mod in modules)


def _fused_block(blk: nn.Module, x: torch.Tensor, weight: Callable[[nn.Linear, int], torch.Tensor]) -> torch.Tensor:
    """One block as oneDNN ops: bias, GELU and the residual adds ride in the matmuls.

    The same computation as ``Block.forward`` (same modules, weights and SDPA call); only the
    elementwise work is fused into the GEMM epilogues instead of separate passes over memory.
    ``weight(linear, rows)`` gives the weight to use (plain, or pre-packed for oneDNN).
    """
    mk = torch.ops.mkldnn
    a, m = blk.attn, blk.mlp
    b, n, c = x.shape
    rows = b * n
    x = x.reshape(rows, c)
    if x.dtype == torch.float32:  # MKL's sgemm is faster than oneDNN's for the unfused qkv matmul
        qkv = F.linear(blk.norm1(x), a.qkv.weight, a.qkv.bias)
    else:
        qkv = mk._linear_pointwise(blk.norm1(x), weight(a.qkv, rows), a.qkv.bias, "none", [], "")
    q, k, v = qkv.reshape(b, n, 3, a.num_heads, a.head_dim).permute(2, 0, 3, 1, 4).unbind(0)
    o = F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(rows, -1)
    x = mk._linear_pointwise.binary(o, x, weight(a.proj, rows), a.proj.bias, "add")
    h = mk._linear_pointwise(blk.norm2(x), weight(m.fc1, rows), m.fc1.bias, "gelu", [], "none")
    x = mk._linear_pointwise.binary(h, x, weight(m.fc2, rows), m.fc2.bias, "add")
    return x.reshape(b, n, c)


def _plain_weight(lin: nn.Linear, rows: int) -> torch.Tensor:
    return lin.weight


class _InferenceBlocks(nn.Sequential):
    """The blocks (same children, same state-dict keys) with a fused CPU inference path.

    Eager ViT inference on a CPU spends 10-25% of its time outside the matmuls (bias copies,
    GELU, residual adds); oneDNN's fused linear ops remove those passes (fp32 and bf16). Used only when
    nothing needs the unfused graph: no autograd, no tracing/compiling, no hooks on a block,
    stock blocks in eval mode; otherwise this is ``nn.Sequential``.
    Set ``enc.blocks.fuse = False`` to run the unfused blocks (for comparison or debugging).
    """

    fuse: bool = True

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        if not self._can_fuse(x):
            return super().forward(x)
        return _in_row_chunks(self._fused, x, x.shape[1])

    def _fused(self, x: torch.Tensor) -> torch.Tensor:
        weight = self._packed_weight if x.dtype == torch.bfloat16 else _plain_weight
        for blk in self:
            x = _fused_block(blk, x, weight)
        return x

    def _packed_weight(self, lin: nn.Linear, rows: int) -> torch.Tensor:
        """bf16 weights re-laid out once for oneDNN's AMX kernels, instead of on every call.

        Worth ~20% at batch 1 (the reorder costs as much as a small matmul); costs one extra copy
        of the linear weights (~170 MB for ViT-B in bf16). Refreshed when a weight changes.
        """
        w = lin.weight
        key = (w.data_ptr(), w._version, w.dtype, tuple(w.shape))
        cache = self.__dict__.setdefault("_packed", {})
        hit = cache.get(id(lin))
        if hit is None or hit[0] != key:
            with torch.inference_mode(False), torch.no_grad():
                hit = cache[id(lin)] = (key, torch.ops.mkldnn._reorder_linear_weight(w.detach(), rows))
        return hit[1]

    def __getstate__(self) -> Dict[str, Any]:
        state = dict(self.__dict__)
        state.pop("_packed", None)  # derived, opaque oneDNN layouts: rebuilt on use
        state.pop("_plain_cache", None)
        return state

    def _apply(self, fn, *args, **kwargs):  # .to()/.half(): the packed copies are stale
        self.__dict__.pop("_packed", None)
        return super()._apply(fn, *args, **kwargs)

    def _can_fuse(self, x: torch.Tensor) -> bool:
        if (not self.fuse or x.device.type != "cpu" or x.dim() != 3 or len(self) == 0
                or not _mkldnn_fused(x.dtype) or _tracing()):
            return False
        if torch.is_grad_enabled() and (x.requires_grad or any(p.requires_grad for p in self[0].parameters())):
            return False
        return not _has_hooks(()) and all(self._block_ok(blk) for blk in self)

    def _block_ok(self, blk: nn.Module) -> bool:
        """:func:`_plain_block` and no hooks, with the structure check cached (batch 1 is ~45 ms)."""
        a, m = blk._modules.get("attn"), blk._modules.get("mlp")
        sig = (tuple(map(id, blk._modules.values())), blk.training,
               tuple(map(id, a._modules.values())) if a is not None else (), getattr(a, "fused_attn", None),
               tuple(map(id, m._modules.values())) if m is not None else ())
        cache = self.__dict__.setdefault("_plain_cache", {})
        hit = cache.get(id(blk))
        if hit is None or hit[0] != sig:
            hit = cache[id(blk)] = (sig, _plain_block(blk), tuple(blk.modules()))
        return hit[1] and not _has_hooks(hit[2])


class STPEncoder(VisionTransformer, ModelHubMixin, library_name="stp-hub", license="apache-2.0",
                 pipeline_tag="image-feature-extraction", tags=["robotics", "vit", "stp"],
                 model_card_template=_FALLBACK_CARD):
    """A plain ViT whose ``forward`` returns the [CLS] token after the final LayerNorm.

    State-dict keys are the published ones (``cls_token``, ``pos_embed``, ``patch_embed.proj``,
    ``blocks.N.*``, ``norm``), so published encoder weights load key for key.

    It is a ``huggingface_hub.ModelHubMixin``: ``save_pretrained`` / ``push_to_hub`` write
    stp_hub's format (through :func:`stp_hub.loader.save_pretrained`) and ``from_pretrained``
    goes through :func:`stp_hub.load_stp`, which loads strictly.
    """

    def __init__(self, arch: ArchConfig = ArchConfig(), data_config: Optional[DataConfig] = None,
                 name: Optional[str] = None, *, random_init: bool = True) -> None:
        # random_init=False skips the weight initialisation: the loader builds on the meta
        # device and assigns the loaded tensors, so initialising them first is wasted time.
        super().__init__(
            img_size=arch.img_size, patch_size=arch.patch_size, embed_dim=arch.embed_dim,
            depth=arch.depth, num_heads=arch.num_heads, mlp_ratio=arch.mlp_ratio,
            qkv_bias=arch.qkv_bias, num_classes=0, norm_layer=partial(nn.LayerNorm, eps=arch.norm_eps),
            weight_init="" if random_init else "skip",
        )
        self.blocks = _InferenceBlocks(*self.blocks)  # same modules and keys; fused CPU inference
        self.arch = arch
        self.data_config = data_config or DataConfig(input_size=(arch.img_size, arch.img_size))
        self.model_name = name
        #: Where the weights came from (file, hub repo, content identity); set by the loader.
        self.source_info: Dict[str, Any] = {}
        # The table is a fixed function of the grid, not a parameter: keep it as a buffer so it
        # is saved (the published files hold it) but never trained or decayed.
        del self.pos_embed
        self.register_buffer("pos_embed", sincos_pos_table(*arch.grid_size, arch.embed_dim))
        self._pos_cache: Dict[Tuple[Any, ...], torch.Tensor] = {}
        #: Normalisation folded into the patch-embed conv for uint8 input (see ``_folded_patch_embed``).
        self._fold_cache: Optional[Tuple[Tuple[Any, ...], torch.Tensor, torch.Tensor]] = None
        #: ``compile_for_inference`` settings and the compiled callables (None: eager).
        self._compile_opts: Optional[Dict[str, Any]] = None
        self._compiled: Optional[Dict[str, Any]] = None
        self._weights_epoch = next(_EPOCHS)  # see _traced_features
        self._frozen = False
        self.freeze()

    # ------------------------------------------------------------------ properties
    @property
    def patch_size(self) -> int:
        return self.arch.patch_size

    @property
    def dtype(self) -> torch.dtype:
        return self.cls_token.dtype

    @property
    def device(self) -> torch.device:
        return self.cls_token.device

    @property
    def is_frozen(self) -> bool:
        return self._frozen

    def expected_layout(self) -> Dict[str, Tuple[int, ...]]:
        return encoder_layout(self.arch)

    # ------------------------------------------------------------------ freezing
    def freeze(self) -> "STPEncoder":
        """No gradients, eval mode, and eval mode kept through a parent's ``.train()``."""
        for p in self.parameters():
            p.requires_grad_(False)
        self._frozen = True
        return super().train(False)

    def unfreeze(self) -> "STPEncoder":
        """Make every parameter trainable (for fine-tuning); the mode is left as it is."""
        for p in self.parameters():
            p.requires_grad_(True)
        self._frozen = False
        self._drop_compiled("unfreeze()")  # compiled code has the frozen weights baked in
        return self

    def train(self, mode: bool = True) -> "STPEncoder":
        return super().train(mode and not self._frozen)

    # ------------------------------------------------------------------ position table
    def _pos_table(self, gh: int, gw: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
        if (gh, gw) == self.arch.grid_size:
            table = self.pos_embed
            if table.dtype == dtype or _tracing():
                return table.to(dtype)
            # A bf16/fp16 model would cast the float32 buffer on every call: cast it once.
            key = ("buffer", dtype, table.device, table.data_ptr(), table._version)
            cached = self._pos_cache.get(key)
            if cached is None:
                cached = self._pos_cache[key] = table.to(dtype)
            return cached
        key = (gh, gw, dtype, device)
        table = self._pos_cache.get(key)
        if table is None:
            if len(self._pos_cache) > 16:
                self._pos_cache.clear()
            table = sincos_pos_table(gh, gw, self.embed_dim).to(device=device, dtype=dtype)
            self._pos_cache[key] = table
        return table

    def _pos_embed(self, x: torch.Tensor) -> torch.Tensor:
        # the dynamic-size patch embed hands us NHWC patches; add the exact table for this grid.
        b, gh, gw, c = x.shape
        x = x.reshape(b, gh * gw, c)
        table = self._pos_table(gh, gw, x.dtype, x.device)
        if _tracing() or (torch.is_grad_enabled() and (x.requires_grad or self.cls_token.requires_grad)):
            x = torch.cat([self.cls_token.expand(b, -1, -1).to(x.dtype), x], dim=1)
            return self.pos_drop(x + table)
        # Inference: write [CLS] and patches + table straight into the output (one pass over the
        # tokens instead of cat + add); the same additions, so the same values.
        out = x.new_empty((b, 1 + gh * gw, c))
        out[:, :1] = self.cls_token.to(x.dtype) + table[:, :1]
        torch.add(x, table[:, 1:], out=out[:, 1:])
        return self.pos_drop(out)

    def _apply(self, fn, *args, **kwargs):  # .to()/.cuda()/.half() invalidate cached tables
        self._pos_cache = {}
        self._fold_cache = None
        self._drop_compiled(None)  # recompiled lazily for the new dtype/device
        table = self._buffers.get("pos_embed")
        out = super()._apply(fn, *args, **kwargs)
        # The fixed table stays exact float32 whatever the weights' dtype (it is cast per forward),
        # so a bf16/fp16 model's state_dict() and save_pretrained() still hold the exact formula.
        new = self._buffers.get("pos_embed")
        if (table is not None and new is not None and table.dtype == torch.float32
                and new.dtype != torch.float32 and new.is_floating_point()):
            # a copy: the loaded table may be a view of the memory-mapped file, and keeping it
            # would keep the whole float32 file resident after a bf16/fp16 cast
            self._buffers["pos_embed"] = table.to(new.device, copy=True)
        return out

    # ------------------------------------------------------------------ input checks
    def check_input(self, x: Any) -> torch.Tensor:
        """Validate a normalised batch and cast it to the weights' dtype and device."""
        if not isinstance(x, torch.Tensor):
            raise TypeError(f"expected a torch.Tensor of shape (N, 3, H, W), got {type(x).__name__}; "
                            "use enc.extract(...) for PIL images or numpy arrays")
        if x.ndim != 4:
            hint = " (add a batch dimension with x.unsqueeze(0))" if x.ndim == 3 else ""
            raise ValueError(f"expected a 4-D batch (N, 3, H, W), got shape {tuple(x.shape)}{hint}")
        if x.shape[1] != 3:
            hint = " (channels-last? use x.permute(0, 3, 1, 2))" if x.shape[-1] == 3 else ""
            raise ValueError(f"expected 3 input channels (RGB) in dim 1, got shape {tuple(x.shape)}{hint}; "
                             "enc.extract(...) converts grayscale/RGBA")
        if not x.is_floating_point():
            raise ValueError(f"expected a normalised float tensor, got dtype {x.dtype}; "
                             "pass uint8 images to enc.extract(...), which normalises them")
        h, w = x.shape[-2:]
        p = self.patch_size
        if h % p or w % p or h == 0 or w == 0:
            raise ValueError(f"image size {h}x{w} is not a multiple of the patch size {p}: "
                             f"resize to e.g. {max(p, round(h / p) * p)}x{max(p, round(w / p) * p)}, "
                             "or use enc.extract(...), which resizes to the data config")
        if x.shape[0] == 0:
            raise ValueError("empty batch: expected at least one image")
        return x.to(device=self.device, dtype=self.dtype)

    # ------------------------------------------------------------------ forward variants
    def forward_tokens(self, x: torch.Tensor) -> torch.Tensor:
        """All tokens ``(N, 1 + L, D)`` after the final LayerNorm; token 0 is [CLS]."""
        return self._run_features("tokens", self.check_input(x))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """The [CLS] feature ``(N, D)`` after the final LayerNorm, as the paper's policies use it.

        With a classifier head (``reset_classifier(n)``, or timm's ``num_classes=n``) it returns
        the head's logits instead; with ``num_classes=0`` the head is the identity.
        """
        return self.forward_head(self.forward_tokens(x))

    def forward_feature_map(self, x: torch.Tensor) -> torch.Tensor:
        """Patch tokens as a map ``(N, D, H/16, W/16)`` for token- and map-based policies."""
        x = self.check_input(x)
        gh, gw = x.shape[-2] // self.patch_size, x.shape[-1] // self.patch_size
        tokens = self._run_features("tokens", x)[:, self.num_prefix_tokens:]
        return tokens.transpose(1, 2).reshape(x.shape[0], self.embed_dim, gh, gw)

    def forward_intermediates(self, x: torch.Tensor, *args: Any, **kwargs: Any):  # type: ignore[override]
        """timm's ``forward_intermediates`` (chosen blocks, NCHW or NLC) with input checks."""
        return super().forward_intermediates(self.check_input(x), *args, **kwargs)

    @torch.inference_mode()
    def extract(self, images: Any, batch_size: int = 32, *, device: Union[str, torch.device, None] = None,
                out_dtype: torch.dtype = torch.float32, progress: bool = False,
                num_threads: Optional[int] = None) -> torch.Tensor:
        """[CLS] features ``(N, D)`` (float32, CPU) from raw images of any supported kind.

        ``images``: a PIL image or list of them, a uint8 numpy array HWC/NHWC, or a torch
        uint8/float tensor NCHW/NHWC (float means [0, 1]). Images are resized batched on
        tensors according to ``self.data_config``. uint8 pixels skip the normalisation pass:
        it is folded into the patch-embed conv. ``num_threads`` sets torch's intra-op threads
        for this call only (``None``: the process setting).

        On CUDA, batches go through pinned memory with non-blocking copies and features stay on
        the GPU until the end, so the CPU prepares batch i+1 while the GPU runs batch i.
        """
        from .transforms import Preprocessor  # transforms sit above the encoder

        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if device is not None and not _same_device(torch.device(device), self.device):
            raise ValueError(f"the encoder lives on {self.device}; move it with enc.to({str(device)!r}) "
                             "before extract(device=...)")
        pre = getattr(self, "_preprocessor", None)
        if pre is None or pre.cfg != self.data_config:  # one per data config, not one per call
            pre = self._preprocessor = Preprocessor(self.data_config)
        with thread_limit(num_threads):
            parsed = pre.as_images(images)
            batches: Iterable[torch.Tensor] = pre.resize_batches(parsed, batch_size)
            if progress:
                from tqdm.auto import tqdm

                n = parsed.shape[0] if isinstance(parsed, torch.Tensor) else len(parsed)
                batches = tqdm(batches, total=-(-n // batch_size), desc="extract", unit="batch")
            cuda = self.device.type == "cuda"
            fold = self._can_fold()
            outs = []
            for x in batches:  # uint8 or [0, 1] float at the input size, not normalised
                if cuda and x.device.type == "cpu":
                    x = x.pin_memory()
                if x.dtype == torch.uint8 and fold:
                    x = x.to(self.device, non_blocking=True)
                    feats = self._run_features("uint8", x, self._folded_patch_embed())
                else:
                    feats = self._run_features("tokens", pre.normalise(x, self.device, self.dtype))
                # copy the [CLS] row out so the batch's token tensor is freed; stays on the device
                outs.append(feats[:, 0].to(dtype=out_dtype, copy=True))
            return torch.cat(outs, 0).to("cpu")

    # ------------------------------------------------------------------ fast inference paths
    def _can_fold(self) -> bool:
        """Whether the uint8 fast path applies: a plain conv patch embed returning NHWC patches."""
        pe = self.patch_embed
        proj = getattr(pe, "proj", None)
        return (isinstance(proj, nn.Conv2d) and proj.in_channels == len(self.data_config.mean) == 3
                and not getattr(pe, "flatten", True) and not getattr(pe, "dynamic_img_pad", False)
                and str(getattr(pe, "output_fmt", "")).endswith("NHWC"))

    def _fold_patch_embed(self) -> Tuple[torch.Tensor, torch.Tensor]:
        """The patch-embed conv with ``(x / 255 - mean) / std`` folded in, in the weights' dtype.

        ``conv(W, b)((x/255 - m)/s) = conv(W / (255 s), b - sum W m / s)(x)`` exactly; the folded
        weights are computed in float64 and rounded once to the weights' dtype.
        """
        proj = self.patch_embed.proj
        w = proj.weight.detach().to("cpu", torch.float64)
        mean = torch.tensor(self.data_config.mean, dtype=torch.float64).view(1, -1, 1, 1)
        std = torch.tensor(self.data_config.std, dtype=torch.float64).view(1, -1, 1, 1)
        bias = (proj.bias.detach().to("cpu", torch.float64) if proj.bias is not None
                else torch.zeros(w.shape[0], dtype=torch.float64))
        wf = w / (255.0 * std)
        bf = bias - (w * (mean / std)).sum(dim=(1, 2, 3))
        return (wf.to(proj.weight.device, proj.weight.dtype), bf.to(proj.weight.device, proj.weight.dtype))

    def _folded_patch_embed(self) -> Tuple[torch.Tensor, torch.Tensor]:
        """:meth:`_fold_patch_embed`, cached until the weights, their dtype/device or the data config change."""
        proj = self.patch_embed.proj
        b = proj.bias
        key = (proj.weight.data_ptr(), proj.weight._version, proj.weight.dtype, proj.weight.device,
               None if b is None else (b.data_ptr(), b._version), self.data_config.mean, self.data_config.std)
        if self._fold_cache is None or self._fold_cache[0] != key:
            with torch.inference_mode(False), torch.no_grad():
                wf, bf = self._fold_patch_embed()
            self._fold_cache = (key, wf, bf)
        return self._fold_cache[1], self._fold_cache[2]

    def _forward_features_uint8(self, x: torch.Tensor, folded: Tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
        """``forward_features`` of raw 0-255 pixels ``(N, 3, H, W)`` with the normalisation folded in.

        The same modules as ``forward_features``; only the patch-embed conv uses the
        folded weights, and uint8 -> bf16/fp16/fp32 is exact, so no normalised image is made.
        """
        w, b = folded
        proj = self.patch_embed.proj
        x = F.conv2d(x.to(w.dtype), w, b, stride=proj.stride, padding=proj.padding)
        x = self.patch_embed.norm(x.permute(0, 2, 3, 1))  # NHWC, as the dynamic-size patch embed returns
        x = self._pos_embed(x)
        x = self.patch_drop(x)
        x = self.norm_pre(x)
        x = self.blocks(x)
        return self.norm(x)

    def compile_for_inference(self, *, backend: str = "inductor", freezing: bool = True,
                              dynamic: Optional[bool] = None) -> "STPEncoder":
        """Run ``forward``/``extract`` through ``torch.compile`` (opt-in; eager is the default).

        With inductor and ``freezing`` (the default) the frozen weights become constants of the
        compiled code: linear weights are pre-packed for oneDNN/MKL and GELU/bias/residual adds
        are fused into the matmuls, which is where a CPU spends its non-matmul time. The first
        call for each new input shape compiles (tens of seconds on a small CPU). Changing the
        weights (``load_state_dict``, ``unfreeze``, ``.to()``) drops the compiled code; it is
        rebuilt lazily. If compilation fails (no C++ compiler, unsupported platform) stp_hub
        warns once and runs eager. Returns ``self``.
        """
        self._compile_opts = {"backend": backend, "freezing": bool(freezing), "dynamic": dynamic}
        self._drop_compiled()  # a fresh call also picks up weights changed in place
        self._compile_now()
        return self

    @property
    def is_compiled(self) -> bool:
        """Whether calls go through ``torch.compile`` (False after a failed compilation)."""
        return self._compile_opts is not None

    def _compile_now(self) -> None:
        opts = self._compile_opts
        if opts is None:
            return
        try:
            self._compiled = {"owner": id(self),  # a deepcopy must not call into the original module
                              "fn": torch.compile(self._traced_features, backend=opts["backend"],
                                                  dynamic=opts["dynamic"])}
        except Exception as e:  # noqa: BLE001 - any failure means: run eager
            self._compile_failed(e)

    def _traced_features(self, kind: str, x: torch.Tensor, *extra: Any) -> torch.Tensor:
        """What ``torch.compile`` traces. It branches on ``_weights_epoch`` so dynamo guards on it:
        frozen weights are constants of the compiled code, and the same tensors refilled in place
        (``load_state_dict``) would otherwise pass every guard and run with the old values."""
        if self._weights_epoch < 0:
            raise AssertionError("unreachable")
        return self.forward_features(x) if kind == "tokens" else self._forward_features_uint8(x, *extra)

    def _compile_config(self) -> Any:
        """inductor's ``freezing`` for this call only (compilation happens inside the first call).

        ``torch.compile(options={"freezing": True})`` is not honoured by the freezing pass, and
        setting the global flag would change the user's other compiled models.
        """
        opts = self._compile_opts or {}
        if opts.get("freezing") and opts.get("backend") == "inductor":
            from torch._inductor import config as inductor_config

            return inductor_config.patch(freezing=True)
        return _nullcontext()

    def _compile_failed(self, error: BaseException) -> None:
        first = " ".join(str(error).split())[:300] or type(error).__name__
        warnings.warn(f"torch.compile failed ({type(error).__name__}: {first}); stp_hub runs this encoder eager "
                      "(same results, slower). Call enc.compile_for_inference() again to retry.",
                      RuntimeWarning, stacklevel=3)
        self._compile_opts = None
        self._compiled = None

    def _drop_compiled(self, reason: Optional[str] = None) -> None:
        """Weights, dtype or device changed: the next call recompiles (the settings stay)."""
        self._compiled = None
        self._weights_epoch = next(_EPOCHS)

    def _run_features(self, kind: str, x: torch.Tensor, *extra: Any) -> torch.Tensor:
        """Eager ``forward_features`` / uint8 path, or its compiled version after ``compile_for_inference``."""
        eager = self.forward_features if kind == "tokens" else self._forward_features_uint8
        if self._compile_opts is None or not self._frozen or _tracing():
            return eager(x, *extra)
        if self._compiled is None or self._compiled.get("owner") != id(self):
            self._compile_now()
            if self._compiled is None:
                return eager(x, *extra)
        try:
            with self._compile_config():
                return self._compiled_in_chunks(kind, x, *extra)
        except Exception as e:  # noqa: BLE001
            out = eager(x, *extra)  # a genuinely bad input raises here, exactly as without compile
            self._compile_failed(e)
            return out

    def _compiled_in_chunks(self, kind: str, x: torch.Tensor, *extra: Any) -> torch.Tensor:
        """The compiled features; on CPU a large batch runs in row chunks, as the eager fused blocks do."""
        fn = self._compiled["fn"]
        if x.device.type != "cpu":
            return fn(kind, x, *extra)
        tokens = 1 + (x.shape[-2] // self.patch_size) * (x.shape[-1] // self.patch_size)
        return _in_row_chunks(lambda chunk, *e: fn(kind, chunk, *e), x, tokens, *extra)

    def load_state_dict(self, state_dict: Mapping[str, Any], strict: bool = True, assign: bool = False):  # type: ignore[override]
        out = super().load_state_dict(state_dict, strict=strict, assign=assign)
        self._pos_cache = {}
        self._fold_cache = None
        self._drop_compiled("load_state_dict()")  # frozen constants would be stale
        return out

    def __getstate__(self) -> Dict[str, Any]:
        state = dict(self.__dict__)
        state["_compiled"] = None  # compiled callables are bound to this instance and not picklable
        return state

    # ------------------------------------------------------------------ huggingface_hub mixin
    def _save_pretrained(self, save_directory: Path) -> None:
        """stp_hub's format (config.json + model.safetensors + README.md card), atomically per file."""
        from .loader import save_pretrained  # the loader sits above the encoder

        save_pretrained(self, save_directory)

    @classmethod
    def from_pretrained(cls, pretrained_model_name_or_path: Union[str, "os.PathLike[str]"] = "vit-b16", *,
                        force_download: bool = False, token: Union[str, bool, None] = None,
                        cache_dir: Union[str, "os.PathLike[str]", None] = None, local_files_only: bool = False,
                        revision: Optional[str] = None, **load_kwargs: Any) -> "STPEncoder":
        """Any source :func:`stp_hub.load_stp` accepts, plus plain hub repo ids in stp_hub's format.

        The mixin's generic version first downloads ``config.json`` and maps its keys onto
        ``__init__`` arguments; stp_hub's config describes the architecture itself, so this goes
        straight to :meth:`_from_pretrained`. Loading is strict: a missing or extra tensor is an error.
        """
        return cls._from_pretrained(model_id=str(pretrained_model_name_or_path), revision=revision,
                                    cache_dir=cache_dir, force_download=force_download,
                                    local_files_only=local_files_only, token=token, **load_kwargs)

    @classmethod
    def _from_pretrained(cls, *, model_id: str, revision: Optional[str], cache_dir: Any, force_download: bool,
                         local_files_only: bool, token: Union[str, bool, None], **load_kwargs: Any) -> "STPEncoder":
        from .loader import HF_HUB_PREFIX, load_stp
        from .registry import is_registered, list_models, get_variant

        if force_download:
            raise ValueError("force_download is not supported: stp_hub verifies downloads against the hub's "
                             "hash and evicts bad copies itself; to refetch anyway, delete the file from the "
                             "Hugging Face cache")
        source = model_id
        if not (is_registered(model_id) or model_id.startswith(HF_HUB_PREFIX) or os.path.exists(model_id)
                or os.path.exists(os.path.expanduser(model_id))):
            published = [n for n in list_models(pretrained=True) if get_variant(n).source.repo_id == model_id]
            if published:  # the authors' repo holds .pth files: load it as the registered variant
                source = published[0]
                load_kwargs.setdefault("repo_id", model_id)
            elif "/" in model_id and not model_id.startswith(("/", ".", "~", "\\")) and not model_id.endswith(
                    (".pth", ".pt", ".bin", ".ckpt", ".safetensors")):  # "owner/repo", not a missing path
                source = HF_HUB_PREFIX + model_id
        return load_stp(source, revision=revision, cache_dir=cache_dir, token=token,
                        local_files_only=True if local_files_only else None, **load_kwargs)

    def extra_repr(self) -> str:
        a = self.arch
        return (f"name={self.model_name!r}, embed_dim={a.embed_dim}, depth={a.depth}, heads={a.num_heads}, "
                f"patch={a.patch_size}, frozen={self._frozen}")


def build_encoder(arch: ArchConfig, state_dict: Optional[Mapping[str, torch.Tensor]] = None, *,
                  data_config: Optional[DataConfig] = None, name: Optional[str] = None,
                  device: Union[str, torch.device, None] = None, dtype: DTypeLike = None) -> STPEncoder:
    """Build an encoder, optionally from an already-checked encoder state dict.

    With a state dict the module is built on the meta device and the tensors are assigned,
    not copied, so memory-mapped weights stay memory-mapped until cast or moved.
    """
    torch_dtype = resolve_dtype(dtype)
    if state_dict is None:
        enc = STPEncoder(arch, data_config, name)
    else:
        with torch.device("meta"):
            enc = STPEncoder(arch, data_config, name, random_init=False)
        enc.load_state_dict(dict(state_dict), strict=True, assign=True)
        if enc.cls_token.dtype != torch.float32 and torch_dtype is None:
            torch_dtype = torch.float32
        enc.freeze()  # assign=True replaced the parameters: re-apply requires_grad=False
    if device is not None or torch_dtype is not None:
        enc.to(device=device, dtype=torch_dtype)
    return enc
