"""The frozen STP encoder: timm's ``VisionTransformer`` with STP's fixed sin-cos table.

STP never learns its position table, so instead of timm's bicubic resampling of a learned
``pos_embed`` the exact table is regenerated for any grid (224 -> 14x14, 240x320 -> 15x20).
The module is frozen by default and stays in eval mode when a parent policy calls
``.train()``, because a frozen encoder is how the paper evaluates it.
"""

from __future__ import annotations

from functools import partial
from typing import Any, Dict, Iterable, List, Mapping, Optional, Tuple, Union

import torch
from timm.models.vision_transformer import VisionTransformer
from torch import nn

from .layout import encoder_layout, sincos_pos_table
from .registry import ArchConfig, DataConfig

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


class STPEncoder(VisionTransformer):
    """A plain ViT whose ``forward`` returns the [CLS] token after the final LayerNorm.

    State-dict keys are the published ones (``cls_token``, ``pos_embed``, ``patch_embed.proj``,
    ``blocks.N.*``, ``norm``), so published encoder weights load key for key.
    """

    def __init__(self, arch: ArchConfig = ArchConfig(), data_config: Optional[DataConfig] = None,
                 name: Optional[str] = None) -> None:
        super().__init__(
            img_size=arch.img_size, patch_size=arch.patch_size, embed_dim=arch.embed_dim,
            depth=arch.depth, num_heads=arch.num_heads, mlp_ratio=arch.mlp_ratio,
            qkv_bias=arch.qkv_bias, num_classes=0, global_pool="token", class_token=True,
            norm_layer=partial(nn.LayerNorm, eps=arch.norm_eps), dynamic_img_size=True,
        )
        self.arch = arch
        self.data_config = data_config or DataConfig(input_size=(arch.img_size, arch.img_size))
        self.model_name = name
        #: Where the weights came from (file, hub repo, content identity); set by the loader.
        self.source_info: Dict[str, Any] = {}
        # The table is a fixed function of the grid, not a parameter: keep it as a buffer so it
        # is saved (the published files hold it) but never trained or decayed.
        del self.pos_embed
        self.register_buffer("pos_embed", sincos_pos_table(*arch.grid_size, arch.embed_dim))
        self._pos_cache: Dict[Tuple[int, int, torch.dtype, torch.device], torch.Tensor] = {}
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
        return self

    def train(self, mode: bool = True) -> "STPEncoder":
        return super().train(mode and not self._frozen)

    # ------------------------------------------------------------------ position table
    def _pos_table(self, gh: int, gw: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
        if (gh, gw) == self.arch.grid_size:
            return self.pos_embed.to(dtype)
        key = (gh, gw, dtype, device)
        table = self._pos_cache.get(key)
        if table is None:
            if len(self._pos_cache) > 16:
                self._pos_cache.clear()
            table = sincos_pos_table(gh, gw, self.embed_dim).to(device=device, dtype=dtype)
            self._pos_cache[key] = table
        return table

    def _pos_embed(self, x: torch.Tensor) -> torch.Tensor:
        # timm's dynamic_img_size path hands us NHWC patches; add the exact table for this grid.
        b, gh, gw, c = x.shape
        x = x.reshape(b, gh * gw, c)
        x = torch.cat([self.cls_token.expand(b, -1, -1).to(x.dtype), x], dim=1)
        return self.pos_drop(x + self._pos_table(gh, gw, x.dtype, x.device))

    def _apply(self, fn, *args, **kwargs):  # .to()/.cuda()/.half() invalidate cached tables
        self._pos_cache = {}
        return super()._apply(fn, *args, **kwargs)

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
        return self.forward_features(self.check_input(x))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """The [CLS] feature ``(N, D)`` after the final LayerNorm, as the paper's policies use it."""
        return self.forward_tokens(x)[:, 0]

    def forward_feature_map(self, x: torch.Tensor) -> torch.Tensor:
        """Patch tokens as a map ``(N, D, H/16, W/16)`` for token- and map-based policies."""
        x = self.check_input(x)
        gh, gw = x.shape[-2] // self.patch_size, x.shape[-1] // self.patch_size
        tokens = self.forward_features(x)[:, self.num_prefix_tokens:]
        return tokens.transpose(1, 2).reshape(x.shape[0], self.embed_dim, gh, gw)

    def forward_intermediates(self, x: torch.Tensor, *args: Any, **kwargs: Any):  # type: ignore[override]
        """timm's ``forward_intermediates`` (chosen blocks, NCHW or NLC) with input checks."""
        return super().forward_intermediates(self.check_input(x), *args, **kwargs)

    @torch.inference_mode()
    def extract(self, images: Any, batch_size: int = 32, *, device: Union[str, torch.device, None] = None,
                out_dtype: torch.dtype = torch.float32, progress: bool = False) -> torch.Tensor:
        """[CLS] features ``(N, D)`` (float32, CPU) from raw images of any supported kind.

        ``images``: a PIL image or list of them, a uint8 numpy array HWC/NHWC, or a torch
        uint8/float tensor NCHW/NHWC (float means [0, 1]). Images are resized batched on
        tensors according to ``self.data_config``.
        """
        from .transforms import Preprocessor  # transforms sit above the encoder

        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if device is not None and torch.device(device) != self.device:
            raise ValueError(f"the encoder lives on {self.device}; move it with enc.to({str(device)!r}) "
                             "before extract(device=...)")
        pre = Preprocessor(self.data_config)
        batches: Iterable[torch.Tensor] = pre.batches(images, batch_size, device=self.device, dtype=self.dtype)
        if progress:
            from tqdm.auto import tqdm

            total = -(-pre.num_images(images) // batch_size)
            batches = tqdm(batches, total=total, desc="extract", unit="batch")
        outs = [self.forward_features(x)[:, 0].to("cpu", out_dtype) for x in batches]
        return torch.cat(outs, 0)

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
            enc = STPEncoder(arch, data_config, name)
        enc.load_state_dict(dict(state_dict), strict=True, assign=True)
        if enc.cls_token.dtype != torch.float32 and torch_dtype is None:
            torch_dtype = torch.float32
        enc.freeze()  # assign=True replaced the parameters: re-apply requires_grad=False
    if device is not None or torch_dtype is not None:
        enc.to(device=device, dtype=torch_dtype)
    return enc
