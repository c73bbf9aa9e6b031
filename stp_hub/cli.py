"""``stp-hub``: a thin command line over the library (list, info, extract, convert, attention).

Every error path prints one line, ``stp-hub: error: ...``, and exits non-zero; a traceback
means a bug. ``STP_HUB_DEBUG=1`` shows tracebacks anyway.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

from ._atomic import atomic_write_bytes
from .sources import parse_source
from .io.images import IMAGE_EXTENSIONS, find_images  # noqa: F401  (the one list and finder; names kept here)

OUT_FORMATS = (".npy", ".safetensors", ".pt")


class CLIError(Exception):
    """An error whose message is the whole story (no traceback)."""


# ---------------------------------------------------------------------------- helpers
def checked_out_path(out: str, suffixes: Sequence[str], force: bool, *, also: Sequence[Path] = (),
                     error: type = CLIError) -> Path:
    """``--out`` checked before any work: an allowed suffix, and nothing there (with ``also``,
    e.g. a sidecar file) unless ``--force``. Raises ``error`` with the fix in its message."""
    path = Path(out)
    if path.suffix.lower() not in suffixes:
        raise error(f"--out must end in {', '.join(suffixes)}, got {path.name!r}")
    existing = next((t for t in (path, *also) if t.exists()), None)
    if existing is not None and not force:
        raise error(f"{existing} already exists; pass --force to overwrite it")
    return path


def _sidecar(out: Path) -> Path:
    return out.with_name(out.name + ".json")


def write_features(out: Path, feats: Any, files: Sequence[str], meta: Dict[str, Any]) -> List[Path]:
    """Write features (+ the file order) atomically in the format named by the suffix."""
    import numpy as np
    import torch

    from .checkpoints import save_safetensors_atomic

    suffix = out.suffix.lower()
    record = {**meta, "files": list(files), "shape": list(feats.shape)}
    written = [out]
    if suffix == ".npy":
        import io

        buf = io.BytesIO()
        np.save(buf, feats.numpy())
        atomic_write_bytes(out, buf.getvalue())
        atomic_write_bytes(_sidecar(out), (json.dumps(record, indent=1) + "\n").encode())
        written.append(_sidecar(out))
    elif suffix == ".safetensors":
        save_safetensors_atomic({"features": feats}, out,
                                {"files": json.dumps(list(files)), **{k: json.dumps(v) for k, v in meta.items()}})
    elif suffix == ".pt":
        import io

        buf = io.BytesIO()
        torch.save({"features": feats, **record}, buf)
        atomic_write_bytes(out, buf.getvalue())
    else:  # guarded by the caller
        raise CLIError(f"unknown output format {suffix!r}")
    return written


# ---------------------------------------------------------------------------- commands
def cmd_list(args: argparse.Namespace) -> int:
    from .registry import get_variant, list_models

    for name in list_models():
        v = get_variant(name)
        flag = "weights" if v.has_weights else "no weights"
        print(f"{name:10s} {flag:10s} {v.description}")
    return 0


def cmd_info(args: argparse.Namespace) -> int:
    from .registry import get_variant

    variant = get_variant(args.name)  # an unknown name fails here, before the heavy imports
    from .loader import variant_summary

    print(json.dumps(variant_summary(variant), indent=2))
    return 0


def _load_kwargs(args: argparse.Namespace) -> Dict[str, Any]:
    return {"revision": args.revision, "repo_id": args.repo_id,
            "local_files_only": True if args.offline else None}


def cmd_extract(args: argparse.Namespace) -> int:
    sidecar = [_sidecar(Path(args.out))] if args.out.lower().endswith(".npy") else []
    out = checked_out_path(args.out, OUT_FORMATS, args.force, also=sidecar)
    if args.batch_size < 1:
        raise CLIError(f"--batch-size must be >= 1, got {args.batch_size}")
    files = find_images(args.inputs)
    source = parse_source(args.model)  # a bad model spec fails here, before the torch import
    import torch  # only now: argument and input errors above are reported without the torch import

    from .loader import load_stp
    from .transforms import load_image

    enc = load_stp(source, device=args.device, dtype=args.dtype, **_load_kwargs(args))

    from tqdm.auto import tqdm

    feats = []
    bar = tqdm(total=len(files), desc="extract", unit="img", disable=args.quiet or None)
    try:
        for i in range(0, len(files), args.batch_size):
            chunk = files[i:i + args.batch_size]
            feats.append(enc.extract([load_image(f) for f in chunk], batch_size=args.batch_size))
            bar.update(len(chunk))
    finally:
        bar.close()
    result = torch.cat(feats, 0)
    meta = {"model": args.model, "identity": enc.source_info.get("identity", ""),
            "data_config": enc.data_config.to_dict(), "dtype": str(enc.dtype).replace("torch.", "")}
    written = write_features(out, result, [str(f) for f in files], meta)
    if not args.quiet:
        print(f"wrote {tuple(result.shape)} features of {len(files)} images to "
              f"{', '.join(str(w) for w in written)}", file=sys.stderr)
    return 0


def cmd_convert(args: argparse.Namespace) -> int:
    source = parse_source(args.src)  # a bad spec fails before the torch import
    from .loader import convert

    dst = convert(source, args.dst, overwrite=args.force, **_load_kwargs(args))
    print(f"wrote stp_hub format to {dst} (config.json + model.safetensors)")
    return 0


PICTURE_FORMATS = {".png": "PNG", ".jpg": "JPEG", ".jpeg": "JPEG"}


def cmd_attention(args: argparse.Namespace) -> int:
    out = checked_out_path(args.out, tuple(PICTURE_FORMATS), args.force)
    fmt = PICTURE_FORMATS[out.suffix.lower()]
    if not 0.0 <= args.alpha <= 1.0:
        raise CLIError(f"--alpha must be in [0, 1], got {args.alpha}")
    if not Path(args.image).is_file():
        raise CLIError(f"image {args.image!r} does not exist")
    source = parse_source(args.model)
    import io  # only now: argument errors above are reported without the torch import

    from .attention import attention_picture
    from .loader import load_stp
    from .transforms import load_image

    image = load_image(args.image)
    enc = load_stp(source, device=args.device, dtype=args.dtype, **_load_kwargs(args))
    picture = attention_picture(enc, image, alpha=args.alpha)
    buf = io.BytesIO()
    picture.save(buf, format=fmt)
    atomic_write_bytes(out, buf.getvalue())
    print(f"wrote the last-block [CLS] attention of {args.model} on {args.image} to {out}", file=sys.stderr)
    return 0


def cmd_export_onnx(args: argparse.Namespace) -> int:
    out = checked_out_path(args.out, (".onnx",), args.force)
    parse_source(args.name)  # a bad spec fails before the torch import
    from .export import export_onnx  # torch and the exporter only now

    res = export_onnx(args.name, out, dynamic_batch=args.dynamic_batch, opset=args.opset,
                      batch_size=args.batch_size, overwrite=args.force, check=not args.no_check,
                      **_load_kwargs(args))
    checked = ("not checked (install onnxruntime to compare with torch)" if res.max_abs_diff is None
               else f"max |onnxruntime - torch| = {res.max_abs_diff:.2g}")
    print(f"wrote {out}: input {INPUT_DOC} {tuple(res.input_shape)} -> [CLS] (N, {res.embed_dim}); {checked}",
          file=sys.stderr)
    return 0


INPUT_DOC = "'pixel_values' normalised float32"


# ---------------------------------------------------------------------------- parser
def _add_source_opts(p: argparse.ArgumentParser) -> None:
    p.add_argument("--revision", default=None, help="hub revision (default: main, or STP_HUB_REVISION)")
    p.add_argument("--repo-id", default=None, help="hub repo holding the weights (or STP_HUB_REPO_ID)")
    p.add_argument("--offline", action="store_true", help="use only cached files (like HF_HUB_OFFLINE=1)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="stp-hub", description="STP visual encoders for robot learning.")
    parser.add_argument("--version", action="version", version=_version())
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    p = sub.add_parser("list", help="list model names")
    p.set_defaults(func=cmd_list)

    p = sub.add_parser("info", help="sources, data config and parameter count of a model")
    p.add_argument("name")
    p.set_defaults(func=cmd_info)

    p = sub.add_parser("extract", help="[CLS] features of image files")
    p.add_argument("inputs", nargs="+", help="image files, directories (searched recursively) or globs")
    p.add_argument("--model", default="vit-b16", help="model name, checkpoint path or hf-hub:owner/repo")
    p.add_argument("--out", required=True, help="output file: .npy (+ .npy.json file list), .safetensors or .pt")
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--dtype", default=None, choices=["fp32", "bf16", "fp16"])
    p.add_argument("--device", default=None)
    p.add_argument("--force", action="store_true", help="overwrite an existing output file")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_source_opts(p)
    p.set_defaults(func=cmd_extract)

    p = sub.add_parser("convert", help="convert any published weight file to stp_hub's format")
    p.add_argument("src", help="a published .pth, state dict, .safetensors, or a model name")
    p.add_argument("dst", help="output directory (config.json + model.safetensors)")
    p.add_argument("--force", action="store_true", help="write into a non-empty directory")
    _add_source_opts(p)
    p.set_defaults(func=cmd_convert)

    p = sub.add_parser("attention", help="draw the last block's [CLS] attention over an image (the paper's figure)")
    p.add_argument("image", help="an image file")
    p.add_argument("--model", default="vit-b16", help="model name, checkpoint path or hf-hub:owner/repo")
    p.add_argument("--out", required=True, help="output picture: .png or .jpg")
    p.add_argument("--alpha", type=float, default=0.6, help="strength of the overlay in [0, 1] (default 0.6)")
    p.add_argument("--dtype", default=None, choices=["fp32", "bf16", "fp16"])
    p.add_argument("--device", default=None)
    p.add_argument("--force", action="store_true", help="overwrite an existing output file")
    _add_source_opts(p)
    p.set_defaults(func=cmd_attention)

    p = sub.add_parser("export-onnx", help="export the [CLS] feature to ONNX (checked in onnxruntime if installed)")
    p.add_argument("name", help="model name, checkpoint path or hf-hub:owner/repo")
    p.add_argument("--out", required=True, help="output file, .onnx (written atomically)")
    p.add_argument("--dynamic-batch", action="store_true", help="symbolic batch dimension (default: fixed)")
    p.add_argument("--batch-size", type=int, default=1, help="the fixed batch size (default 1)")
    p.add_argument("--opset", type=int, default=18, help="ONNX opset (default 18)")
    p.add_argument("--no-check", action="store_true", help="skip the onnxruntime comparison with torch")
    p.add_argument("--force", action="store_true", help="overwrite an existing output file")
    _add_source_opts(p)
    p.set_defaults(func=cmd_export_onnx)

    return parser


def _version() -> str:
    from . import __version__

    return f"stp-hub {__version__}"


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from .errors import STPHubError

    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("stp-hub: interrupted; nothing was written", file=sys.stderr)
        return 130
    except (CLIError, STPHubError, ValueError, TypeError, FileExistsError, FileNotFoundError, OSError) as e:
        if os.environ.get("STP_HUB_DEBUG"):
            raise
        msg = " ".join(str(e).split()) or type(e).__name__
        print(f"stp-hub: error: {msg}", file=sys.stderr)
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
