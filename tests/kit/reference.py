"""Plain, explicit reference implementations of the STP encoder and pre-training forward.

Part of the project's independent test kit: it never imports ``stp_hub``, ``timm`` or
``torch.nn`` layers.  Everything is basic tensor algebra (matmul, softmax, ``erf``
GELU, hand-written LayerNorm) on a state dict in the published layout, written from
``tests/data/stp-checkpoint-layout.json`` (``architecture``), the STP paper and MAE
(facebookresearch/mae ``models_mae.py``).  It is deliberately slow and obvious.

Public API

* :func:`reference_encoder_tokens` -- ``(N, 1+L, D)`` tokens after the final ``norm``.
* :func:`reference_cls` -- the ``(N, D)`` [CLS] feature.
* :func:`reference_patch_embed` -- patch embedding as reshape + matmul.
* :func:`reference_pretrain_forward` -- STP's spatial + temporal prediction and loss.
* helpers: :func:`patchify`, :func:`unpatchify`, :func:`random_masking`,
  :func:`pixel_target`, :func:`masked_mse`, :func:`layer_norm`, :func:`gelu`,
  :func:`self_attention`, :func:`cross_attention`.

Decisions on points the spec leaves implicit (also stated where they are coded):

* **Temporal-decoder context gets no positional embedding.**  The spec says
  ``ctx = decoder_embed_2(Z_c)`` and "the same ctx for every block, never updated";
  the paper says Z_c, "acting as the key and value, is kept constant".  ``Z_c`` already
  carries the encoder's sin-cos positions (added to the patch tokens before masking),
  and which patches were kept is not otherwise known to the decoder, so
  ``decoder_pos_embed`` (a full-grid table indexed by the *unshuffled* sequence) is
  only added to the query stream ``x`` after unshuffling, exactly as in MAE.
* **Cross-attention head layout.**  ``q = Linear q(query)`` is split into heads as
  ``(N, Lq, H, hd)``; ``kv = Linear kv(context)`` (width ``2*D``) is split *first* into
  ``k`` then ``v`` (``kv[..., :D]`` is k, ``kv[..., D:]`` is v) and each into heads as
  ``(H, hd)``, i.e. ``kv.reshape(N, Lk, 2, H, hd)`` -- the same convention timm/MAE use
  for ``qkv`` (``reshape(N, L, 3, H, hd)``).  Scale ``hd ** -0.5``; the number of heads
  is the decoder's (16 for ViT-B, head width 32).
* Both decoders share ``mask_token``, ``decoder_pos_embed`` and ``decoder_norm``.
* The pixel target is the *same* (normalised) image tensor the encoder sees, as in
  MAE's ``forward_loss(imgs, ...)``.
"""

from __future__ import annotations

import math
from typing import Dict, Mapping, Optional, Tuple

import torch

from tests.kit.published import sincos_table

__all__ = [
    "reference_sincos",
    "layer_norm",
    "gelu",
    "linear",
    "self_attention",
    "cross_attention",
    "reference_patch_embed",
    "reference_encoder_tokens",
    "reference_cls",
    "patchify",
    "unpatchify",
    "random_masking",
    "pixel_target",
    "masked_mse",
    "reference_encode_masked",
    "reference_spatial_decoder",
    "reference_temporal_decoder",
    "reference_pretrain_forward",
]

#: The sin-cos table (same function as ``_published.sincos_table``).
reference_sincos = sincos_table

Tensor = torch.Tensor
SD = Mapping[str, Tensor]


# ---------------------------------------------------------------------------
# Elementary ops
# ---------------------------------------------------------------------------


def layer_norm(x: Tensor, weight: Tensor, bias: Tensor, eps: float = 1e-6) -> Tensor:
    """LayerNorm over the last dim, biased variance, written out."""
    mu = x.mean(dim=-1, keepdim=True)
    var = ((x - mu) ** 2).mean(dim=-1, keepdim=True)
    return (x - mu) / torch.sqrt(var + eps) * weight + bias


def gelu(x: Tensor) -> Tensor:
    """Exact (erf) GELU."""
    return 0.5 * x * (1.0 + torch.erf(x / math.sqrt(2.0)))


def linear(x: Tensor, weight: Tensor, bias: Optional[Tensor]) -> Tensor:
    """``x @ weight.T + bias`` with ``weight`` of shape ``(out, in)``."""
    y = torch.matmul(x, weight.transpose(0, 1))
    return y + bias if bias is not None else y


def _attend(q: Tensor, k: Tensor, v: Tensor) -> Tensor:
    """q: (N,H,Lq,hd), k/v: (N,H,Lk,hd) -> (N,H,Lq,hd); softmax(q k^T / sqrt(hd)) v."""
    scale = q.shape[-1] ** -0.5
    attn = torch.softmax(torch.matmul(q, k.transpose(-2, -1)) * scale, dim=-1)
    return torch.matmul(attn, v)


def _merge_heads(o: Tensor) -> Tensor:
    """(N,H,L,hd) -> (N,L,H*hd)."""
    n, h, length, hd = o.shape
    return o.transpose(1, 2).reshape(n, length, h * hd)


def self_attention(x: Tensor, sd: SD, prefix: str, num_heads: int) -> Tensor:
    """timm/MAE ``Attention``: ``qkv`` (3D, D) split as ``(3, heads, head_dim)``, q, k, v order.

    ``prefix`` is e.g. ``'blocks.0.attn.'`` (needs ``qkv.*`` and ``proj.*``).
    """
    n, length, d = x.shape
    hd = d // num_heads
    qkv = linear(x, sd[prefix + "qkv.weight"], sd[prefix + "qkv.bias"])
    qkv = qkv.reshape(n, length, 3, num_heads, hd).permute(2, 0, 3, 1, 4)  # (3, N, H, L, hd)
    q, k, v = qkv[0], qkv[1], qkv[2]
    o = _merge_heads(_attend(q, k, v))
    return linear(o, sd[prefix + "proj.weight"], sd[prefix + "proj.bias"])


def cross_attention(x: Tensor, ctx: Tensor, sd: SD, prefix: str, num_heads: int) -> Tensor:
    """Cross-attention of the spec: ``q`` on the query, ``kv`` on the context.

    ``kv`` output (2D) is split into k then v, each split into heads ``(H, hd)``:
    ``kv.reshape(N, Lk, 2, H, hd)`` (see module docstring).  ``prefix`` is e.g.
    ``'decoder_blocks_2.0.cross_attn.'``.
    """
    n, lq, d = x.shape
    lk = ctx.shape[1]
    hd = d // num_heads
    q = linear(x, sd[prefix + "q.weight"], sd[prefix + "q.bias"])
    q = q.reshape(n, lq, num_heads, hd).transpose(1, 2)  # (N, H, Lq, hd)
    kv = linear(ctx, sd[prefix + "kv.weight"], sd[prefix + "kv.bias"])
    kv = kv.reshape(n, lk, 2, num_heads, hd).permute(2, 0, 3, 1, 4)  # (2, N, H, Lk, hd)
    k, v = kv[0], kv[1]
    o = _merge_heads(_attend(q, k, v))
    return linear(o, sd[prefix + "proj.weight"], sd[prefix + "proj.bias"])


def _mlp(x: Tensor, sd: SD, prefix: str) -> Tensor:
    h = gelu(linear(x, sd[prefix + "fc1.weight"], sd[prefix + "fc1.bias"]))
    return linear(h, sd[prefix + "fc2.weight"], sd[prefix + "fc2.bias"])


def _ln(x: Tensor, sd: SD, name: str, eps: float) -> Tensor:
    return layer_norm(x, sd[name + ".weight"], sd[name + ".bias"], eps)


def _block(x: Tensor, sd: SD, prefix: str, num_heads: int, eps: float) -> Tensor:
    """Pre-norm ViT block: x += attn(norm1(x)); x += mlp(norm2(x))."""
    x = x + self_attention(_ln(x, sd, prefix + "norm1", eps), sd, prefix + "attn.", num_heads)
    x = x + _mlp(_ln(x, sd, prefix + "norm2", eps), sd, prefix + "mlp.")
    return x


def _cross_block(x: Tensor, ctx: Tensor, sd: SD, prefix: str, num_heads: int, eps: float) -> Tensor:
    """Temporal-decoder block (spec ``architecture.decoders.temporal``)::

    x += self_attn(norm1(x))
    x += cross_attn(query_norm(x), context_norm(ctx))
    x += mlp(norm2(x))
    """
    x = x + self_attention(_ln(x, sd, prefix + "norm1", eps), sd, prefix + "self_attn.", num_heads)
    x = x + cross_attention(
        _ln(x, sd, prefix + "query_norm", eps),
        _ln(ctx, sd, prefix + "context_norm", eps),
        sd,
        prefix + "cross_attn.",
        num_heads,
    )
    x = x + _mlp(_ln(x, sd, prefix + "norm2", eps), sd, prefix + "mlp.")
    return x


def _n_blocks(sd: SD, prefix: str) -> int:
    idx = {int(k[len(prefix) :].split(".")[0]) for k in sd if k.startswith(prefix)}
    if not idx:
        return 0
    if idx != set(range(len(idx))):
        raise KeyError(f"non-contiguous block indices under {prefix!r}: {sorted(idx)}")
    return len(idx)


def _cast(sd: SD, dtype: Optional[torch.dtype]) -> SD:
    if dtype is None:
        return sd
    return {k: v.to(dtype) for k, v in sd.items()}


def _table(gh: int, gw: int, dim: int, like: Tensor) -> Tensor:
    return torch.from_numpy(sincos_table(gh, gw, dim)).to(dtype=like.dtype, device=like.device)


# ---------------------------------------------------------------------------
# Encoder
# ---------------------------------------------------------------------------


def reference_patch_embed(sd: SD, x: Tensor, *, patch: int = 16) -> Tensor:
    """Patch embedding by reshape + matmul; equals ``conv2d(x, W, b, stride=patch)``
    flattened row-major over the patch grid.

    ``x``: (N, C, H, W) with H, W multiples of ``patch`` -> (N, (H/p)*(W/p), D); token
    ``i*Wp + j`` is the patch at grid row ``i``, column ``j``.  Each patch is flattened
    row-major over ``(C, ph, pw)`` to match ``patch_embed.proj.weight.reshape(D, -1)``.
    """
    w = sd["patch_embed.proj.weight"]
    b = sd["patch_embed.proj.bias"]
    n, c, h, wd = x.shape
    if h % patch or wd % patch:
        raise ValueError(f"input {h}x{wd} is not a multiple of the patch size {patch}")
    gh, gw = h // patch, wd // patch
    cols = (
        x.reshape(n, c, gh, patch, gw, patch)
        .permute(0, 2, 4, 1, 3, 5)  # (N, gh, gw, C, ph, pw)
        .reshape(n, gh * gw, c * patch * patch)
    )
    return linear(cols, w.reshape(w.shape[0], -1), b)


def reference_encoder_tokens(
    sd: SD, x: Tensor, *, num_heads: int, patch: int = 16, eps: float = 1e-6, dtype: Optional[torch.dtype] = None
) -> Tensor:
    """All tokens after the final LayerNorm ``norm``: (N, 1 + L, D); index 0 is [CLS].

    ``x`` is a normalised (N, 3, H, W) batch, H and W multiples of ``patch``.  The
    position table is regenerated from the spec formula for the input's own grid
    ``(H/p, W/p)`` (never read from ``sd``; at 224 both are equal).  ``dtype`` (e.g.
    ``torch.float64``) computes in that precision.
    """
    sd = _cast(sd, dtype)
    if dtype is not None:
        x = x.to(dtype)
    n, _, h, w = x.shape
    gh, gw = h // patch, w // patch
    d = sd["cls_token"].shape[-1]
    pos = _table(gh, gw, d, x)  # (1 + L, D)
    t = reference_patch_embed(sd, x, patch=patch) + pos[1:]
    cls = (sd["cls_token"].reshape(1, 1, d) + pos[:1]).expand(n, 1, d)
    t = torch.cat([cls, t], dim=1)
    for b in range(_n_blocks(sd, "blocks.")):
        t = _block(t, sd, f"blocks.{b}.", num_heads, eps)
    return _ln(t, sd, "norm", eps)


def reference_cls(sd: SD, x: Tensor, **kw) -> Tensor:
    """The [CLS] feature, (N, D) = ``reference_encoder_tokens(sd, x, **kw)[:, 0]``."""
    return reference_encoder_tokens(sd, x, **kw)[:, 0]


# ---------------------------------------------------------------------------
# Pre-training pieces (MAE conventions)
# ---------------------------------------------------------------------------


def patchify(imgs: Tensor, patch: int = 16) -> Tensor:
    """MAE ``patchify``: (N, 3, H, W) -> (N, L, p*p*3), per-patch order (p, q, c)."""
    n, c, h, w = imgs.shape
    gh, gw = h // patch, w // patch
    x = imgs.reshape(n, c, gh, patch, gw, patch)
    x = torch.einsum("nchpwq->nhwpqc", x)
    return x.reshape(n, gh * gw, patch * patch * c)


def unpatchify(x: Tensor, grid: Tuple[int, int], patch: int = 16, chans: int = 3) -> Tensor:
    """Inverse of :func:`patchify` for a ``(gh, gw)`` grid."""
    n = x.shape[0]
    gh, gw = grid
    x = x.reshape(n, gh, gw, patch, patch, chans)
    x = torch.einsum("nhwpqc->nchpwq", x)
    return x.reshape(n, chans, gh * patch, gw * patch)


def random_masking(x: Tensor, ratio: float, noise: Tensor):
    """MAE per-sample random masking with given noise.

    ``argsort(noise)`` ascending; the ``keep = int(L * (1 - ratio))`` smallest-noise
    patches are kept (in that sorted order).  Returns ``(x_kept (N, keep, D),
    mask (N, L) with 1 = removed, ids_restore (N, L), ids_keep (N, keep))``.
    """
    n, length, d = x.shape
    if noise.shape != (n, length):
        raise ValueError(f"noise must have shape {(n, length)}, got {tuple(noise.shape)}")
    keep = int(length * (1 - ratio))
    ids_shuffle = torch.argsort(noise, dim=1)
    ids_restore = torch.argsort(ids_shuffle, dim=1)
    ids_keep = ids_shuffle[:, :keep]
    x_kept = torch.gather(x, 1, ids_keep.unsqueeze(-1).expand(n, keep, d))
    mask = torch.ones(n, length, dtype=x.dtype, device=x.device)
    mask[:, :keep] = 0
    mask = torch.gather(mask, 1, ids_restore)
    return x_kept, mask, ids_restore, ids_keep


def pixel_target(imgs: Tensor, patch: int = 16, norm_pix_loss: bool = True, eps: float = 1e-6) -> Tensor:
    """The regression target: patchified pixels, optionally per-patch normalised with
    ``(t - mean) / sqrt(var + 1e-6)``, ``var`` unbiased (``torch.var`` default)."""
    t = patchify(imgs, patch)
    if norm_pix_loss:
        mean = t.mean(dim=-1, keepdim=True)
        var = t.var(dim=-1, keepdim=True, unbiased=True)
        t = (t - mean) / (var + eps) ** 0.5
    return t


def masked_mse(pred: Tensor, imgs: Tensor, mask: Tensor, *, patch: int = 16, norm_pix_loss: bool = True) -> Tensor:
    """MAE ``forward_loss``: per-patch MSE (mean over the last dim), averaged over
    removed patches only: ``sum(loss * mask) / sum(mask)``."""
    target = pixel_target(imgs, patch, norm_pix_loss)
    loss = ((pred - target) ** 2).mean(dim=-1)
    return (loss * mask).sum() / mask.sum()


def reference_encode_masked(
    sd: SD, imgs: Tensor, noise: Tensor, ratio: float, *, num_heads: int, patch: int = 16, eps: float = 1e-6
):
    """MAE ``forward_encoder``: patch embed, + pos (rows 1..L), mask, prepend
    ``cls_token + pos row 0`` (zeros), blocks, ``norm``.

    Returns ``(Z (N, 1+keep, D), mask, ids_restore)``.
    """
    n, _, h, w = imgs.shape
    gh, gw = h // patch, w // patch
    d = sd["cls_token"].shape[-1]
    pos = _table(gh, gw, d, imgs)
    t = reference_patch_embed(sd, imgs, patch=patch) + pos[1:]
    t, mask, ids_restore, _ = random_masking(t, ratio, noise)
    cls = (sd["cls_token"].reshape(1, 1, d) + pos[:1]).expand(n, 1, d)
    t = torch.cat([cls, t], dim=1)
    for b in range(_n_blocks(sd, "blocks.")):
        t = _block(t, sd, f"blocks.{b}.", num_heads, eps)
    return _ln(t, sd, "norm", eps), mask, ids_restore


def _unshuffle_with_mask_tokens(y: Tensor, sd: SD, ids_restore: Tensor) -> Tensor:
    """MAE: append mask tokens after the kept tokens, unshuffle with ``ids_restore``,
    put [CLS] back in front.  ``y``: (N, 1+keep, Dd) -> (N, 1+L, Dd)."""
    n, _, dd = y.shape
    length = ids_restore.shape[1]
    mask_tokens = sd["mask_token"].reshape(1, 1, dd).expand(n, length + 1 - y.shape[1], dd)
    y_ = torch.cat([y[:, 1:, :], mask_tokens], dim=1)
    y_ = torch.gather(y_, 1, ids_restore.unsqueeze(-1).expand(n, length, dd))
    return torch.cat([y[:, :1, :], y_], dim=1)


def _dec_pos(sd: SD, grid: Tuple[int, int], like: Tensor) -> Tensor:
    dd = sd["mask_token"].shape[-1]
    return _table(grid[0], grid[1], dd, like).unsqueeze(0)


def reference_spatial_decoder(
    sd: SD, z_c: Tensor, ids_restore: Tensor, grid: Tuple[int, int], *, dec_heads: int, eps: float = 1e-6
) -> Tensor:
    """Spatial decoder (``decoder_*_1``): ``decoder_embed_1``, mask tokens, unshuffle,
    + ``decoder_pos_embed`` (regenerated for ``grid``), ``decoder_blocks_1.*``,
    ``decoder_norm``, ``decoder_pred_1``, drop the [CLS] row -> (N, L, p*p*3)."""
    x = linear(z_c, sd["decoder_embed_1.weight"], sd["decoder_embed_1.bias"])
    x = _unshuffle_with_mask_tokens(x, sd, ids_restore)
    x = x + _dec_pos(sd, grid, x)
    for b in range(_n_blocks(sd, "decoder_blocks_1.")):
        x = _block(x, sd, f"decoder_blocks_1.{b}.", dec_heads, eps)
    x = _ln(x, sd, "decoder_norm", eps)
    x = linear(x, sd["decoder_pred_1.weight"], sd["decoder_pred_1.bias"])
    return x[:, 1:, :]


def reference_temporal_decoder(
    sd: SD, z_f: Tensor, ids_restore_f: Tensor, z_c: Tensor, grid: Tuple[int, int], *, dec_heads: int, eps: float = 1e-6
) -> Tensor:
    """Temporal decoder (``decoder_*_2``) -> (N, L, p*p*3).

    ``x = decoder_embed_2(Z_f)``, mask tokens, unshuffle with the future mask, +
    ``decoder_pos_embed``; ``ctx = decoder_embed_2(Z_c)`` with ``Z_c`` the current
    frame's encoder output (incl. [CLS], kept tokens only).

    DECISION: ``ctx`` gets **no** ``decoder_pos_embed``.  The spec states
    ``ctx = decoder_embed_2(Z_c)`` and nothing more; ``Z_c`` already carries the
    encoder's sin-cos positions, and the full-grid decoder table cannot be indexed
    by a shuffled, masked sequence without extra bookkeeping the spec does not
    describe.  The same ``ctx`` feeds every block and is never updated (only the
    per-block ``context_norm`` is applied to it inside the cross-attention).
    """
    x = linear(z_f, sd["decoder_embed_2.weight"], sd["decoder_embed_2.bias"])
    x = _unshuffle_with_mask_tokens(x, sd, ids_restore_f)
    x = x + _dec_pos(sd, grid, x)
    ctx = linear(z_c, sd["decoder_embed_2.weight"], sd["decoder_embed_2.bias"])  # no pos embed
    for b in range(_n_blocks(sd, "decoder_blocks_2.")):
        x = _cross_block(x, ctx, sd, f"decoder_blocks_2.{b}.", dec_heads, eps)
    x = _ln(x, sd, "decoder_norm", eps)
    x = linear(x, sd["decoder_pred_2.weight"], sd["decoder_pred_2.bias"])
    return x[:, 1:, :]


def reference_pretrain_forward(
    sd: SD,
    current: Tensor,
    future: Tensor,
    noise_current: Tensor,
    noise_future: Tensor,
    *,
    num_heads: int = 12,
    dec_heads: int = 16,
    mask_ratio_current: float = 0.75,
    mask_ratio_future: float = 0.95,
    norm_pix_loss: bool = True,
    patch: int = 16,
    eps: float = 1e-6,
    dtype: Optional[torch.dtype] = None,
) -> Dict[str, Tensor]:
    """STP pre-training forward on a (current, future) pair of normalised frames.

    1. ``Z_c, mask_c = encode(current, noise_current, 0.75)``;
       ``Z_f, mask_f = encode(future, noise_future, 0.95)`` (same encoder, MAE masking).
    2. ``pred_current = spatial_decoder(Z_c)``;
       ``pred_future = temporal_decoder(Z_f, ctx=decoder_embed_2(Z_c))``.
    3. ``loss_x = masked_mse(pred_x, frame_x, mask_x)`` (norm-pix target, removed
       patches only); ``loss = loss_current + loss_future`` (1:1).

    Returns a dict with ``loss``, ``loss_current``, ``loss_future``, ``pred_current``,
    ``pred_future`` (N, L, p*p*3), ``mask_current``, ``mask_future`` (N, L; 1 = removed),
    ``ids_restore_current``, ``ids_restore_future``, ``latent_current``,
    ``latent_future`` (encoder outputs incl. [CLS]).
    """
    sd = _cast(sd, dtype)
    if dtype is not None:
        current, future = current.to(dtype), future.to(dtype)
        noise_current, noise_future = noise_current.to(dtype), noise_future.to(dtype)
    if current.shape != future.shape:
        raise ValueError(f"current {tuple(current.shape)} and future {tuple(future.shape)} differ")
    grid = (current.shape[2] // patch, current.shape[3] // patch)
    z_c, mask_c, ids_c = reference_encode_masked(
        sd, current, noise_current, mask_ratio_current, num_heads=num_heads, patch=patch, eps=eps
    )
    z_f, mask_f, ids_f = reference_encode_masked(
        sd, future, noise_future, mask_ratio_future, num_heads=num_heads, patch=patch, eps=eps
    )
    pred_c = reference_spatial_decoder(sd, z_c, ids_c, grid, dec_heads=dec_heads, eps=eps)
    pred_f = reference_temporal_decoder(sd, z_f, ids_f, z_c, grid, dec_heads=dec_heads, eps=eps)
    loss_c = masked_mse(pred_c, current, mask_c, patch=patch, norm_pix_loss=norm_pix_loss)
    loss_f = masked_mse(pred_f, future, mask_f, patch=patch, norm_pix_loss=norm_pix_loss)
    return {
        "loss": loss_c + loss_f,
        "loss_current": loss_c,
        "loss_future": loss_f,
        "pred_current": pred_c,
        "pred_future": pred_f,
        "mask_current": mask_c,
        "mask_future": mask_f,
        "ids_restore_current": ids_c,
        "ids_restore_future": ids_f,
        "latent_current": z_c,
        "latent_future": z_f,
    }
