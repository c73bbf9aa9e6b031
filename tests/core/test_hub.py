"""The download path, with the real huggingface_hub client against a loopback hub.

``HF_ENDPOINT``, ``HF_HUB_OFFLINE`` and ``HF_HOME`` are read when huggingface_hub is
imported, so each scenario runs ``load_stp`` in a fresh subprocess. The fake hub serves a
``yangjiange/STP`` repo with the published file names and random ViT-B weights.
"""

from __future__ import annotations

import json
import textwrap
from pathlib import Path

import pytest

from tests.kit.hubserver import FakeHub, HubFile, run_hf_client

REPO = "yangjiange/STP"

LOAD = textwrap.dedent("""
    import json, sys, torch
    import stp_hub
    try:
        enc = stp_hub.load_stp("vit-b16", **json.loads(sys.argv[1] if len(sys.argv) > 1 else "{}"))
    except stp_hub.STPHubError as e:
        print(json.dumps({"error": type(e).__name__, "message": str(e)}))
        raise SystemExit(3)
    torch.manual_seed(0)
    x = torch.randn(1, 3, 224, 224)
    with torch.no_grad():
        cls = enc(x)
    info = {k: v for k, v in enc.source_info.items() if isinstance(v, (str, int, type(None)))}
    print(json.dumps({"cls": cls[0, :8].tolist(), "info": info}))
""")


def _run(hub, hf_home, stp_cache, *, offline=False, env=None, kwargs=None):
    extra = {"STP_HUB_CACHE": str(stp_cache), **(env or {})}
    code = LOAD if not kwargs else LOAD.replace('sys.argv[1] if len(sys.argv) > 1 else "{}"', repr(json.dumps(kwargs)))
    proc = run_hf_client(code, hub, hf_home, offline=offline, extra_env=extra, timeout=300)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
    assert lines, f"no result (rc={proc.returncode}):\n{proc.stdout}\n{proc.stderr[-3000:]}"
    out = json.loads(lines[-1])
    out["rc"] = proc.returncode
    out["stderr"] = proc.stderr
    return out


@pytest.fixture()
def hub(vitb_files):
    with FakeHub(
        {
            REPO: {
                "stp_vitb_encoder.pth": vitb_files["encoder"],
                "stp_vitb.pth": vitb_files["full"],
                "config.json": b'{"note": "informational"}',
            }
        }
    ) as h:
        yield h


def _downloads(hub):
    return [p for m, p in hub.requests if m == "GET" and "/resolve/" in p]


@pytest.mark.slow
def test_download_then_cached_reload_then_offline(hub, tmp_path, vitb_sd):
    hf_home, cache = tmp_path / "hf", tmp_path / "stp"
    first = _run(hub, hf_home, cache)
    assert first["rc"] == 0, first
    assert first["info"]["source"] == f"{REPO}@main/stp_vitb_encoder.pth"
    assert first["info"]["identity"].startswith("etag:")
    assert any(p.endswith("/stp_vitb_encoder.pth") for p in _downloads(hub))
    assert not any(p.endswith("/stp_vitb.pth") for p in _downloads(hub)), "full file fetched needlessly"

    hub.clear_log()
    second = _run(hub, hf_home, cache)
    assert second["rc"] == 0 and second["cls"] == first["cls"]
    assert not _downloads(hub), "the cached file was downloaded again"
    assert second["info"]["converted"] == first["info"]["converted"]

    hub.clear_log()
    third = _run(hub, hf_home, cache, offline=True)
    assert third["rc"] == 0 and third["cls"] == first["cls"]
    assert hub.requests == [], "requests were made while HF_HUB_OFFLINE=1"


@pytest.mark.slow
def test_fallback_from_encoder_file_to_full_file(hub, tmp_path):
    hub.remove_file(REPO, "stp_vitb_encoder.pth")
    out = _run(hub, tmp_path / "hf", tmp_path / "stp")
    assert out["rc"] == 0, out
    assert out["info"]["source"] == f"{REPO}@main/stp_vitb.pth"
    # offline, the cached full file is found although the encoder file never was
    hub.clear_log()
    off = _run(hub, tmp_path / "hf", tmp_path / "stp", offline=True)
    assert off["rc"] == 0 and off["cls"] == out["cls"] and hub.requests == []


@pytest.mark.slow
def test_same_features_from_either_file(hub, tmp_path):
    a = _run(hub, tmp_path / "hf1", tmp_path / "stp1")
    hub.remove_file(REPO, "stp_vitb_encoder.pth")
    b = _run(hub, tmp_path / "hf2", tmp_path / "stp2")
    assert a["rc"] == b["rc"] == 0 and a["cls"] == b["cls"]


@pytest.mark.slow
@pytest.mark.parametrize("lie", ["truncate", "corrupt"])
def test_bad_download_gives_clear_error_and_does_not_poison_the_cache(lie, hub, tmp_path, vitb_files):
    good = vitb_files["encoder"]
    data = good.read_bytes()
    if lie == "truncate":
        bad = HubFile(good, truncate=len(data) // 2)
    else:
        corrupted = bytearray(data)
        corrupted[len(data) // 2 : len(data) // 2 + 4096] = b"\0" * 4096
        bad = HubFile(good, serve=bytes(corrupted))
    hub.set_file(REPO, "stp_vitb_encoder.pth", bad)
    hf_home, cache = tmp_path / "hf", tmp_path / "stp"
    out = _run(hub, hf_home, cache)
    assert out["rc"] == 3, out
    assert out["error"] in ("DownloadVerificationError", "CheckpointError")
    assert "corrupt" in out["message"] and "downloaded it again (force_download=True)" in out["message"]
    assert "Traceback" not in out["stderr"]
    # the bad copy was re-fetched through huggingface_hub once (not deleted behind its back)
    assert sum(p.endswith("/stp_vitb_encoder.pth") for p in _downloads(hub)) == 2, hub.requests
    # offline, the bad cached copy is refused, never served
    offline = _run(hub, hf_home, cache, offline=True)
    assert offline["rc"] == 3 and offline["error"] == "DownloadVerificationError", offline
    assert "corrupt" in offline["message"] and "HF_HUB_OFFLINE" in offline["message"]
    # once the server is fixed, the next online call downloads and loads it
    hub.set_file(REPO, "stp_vitb_encoder.pth", good)
    fixed = _run(hub, hf_home, cache)
    assert fixed["rc"] == 0, fixed
    assert not list(Path(cache).rglob("*.tmp")), "a temp file was left behind"


@pytest.mark.slow
def test_offline_without_cache_prints_the_paragraph(hub, tmp_path):
    out = _run(hub, tmp_path / "hf", tmp_path / "stp", offline=True)
    assert out["rc"] == 3 and out["error"] == "WeightsUnavailableError"
    msg = out["message"]
    for needle in (
        "stp_vitb_encoder.pth",
        "stp_vitb.pth",
        REPO,
        "HF_HUB_OFFLINE",
        str(tmp_path / "hf"),
        "load_stp('/path/to",
        "STP_HUB_REPO_ID",
    ):
        assert needle in msg, f"{needle!r} missing from: {msg}"
    assert hub.requests == []
    assert "Traceback" not in out["stderr"]


@pytest.mark.slow
def test_repo_id_and_revision_overrides(hub, tmp_path, vitb_files):
    hub.add_repo("someone/STP-mirror", {"stp_vitb_encoder.pth": vitb_files["encoder"]})
    by_env = _run(hub, tmp_path / "hf", tmp_path / "stp", env={"STP_HUB_REPO_ID": "someone/STP-mirror"})
    assert by_env["rc"] == 0 and by_env["info"]["source"].startswith("someone/STP-mirror@main/")
    by_arg = _run(hub, tmp_path / "hf2", tmp_path / "stp2", kwargs={"repo_id": "someone/STP-mirror"})
    assert by_arg["rc"] == 0 and by_arg["info"]["source"].startswith("someone/STP-mirror@main/")
    missing = _run(hub, tmp_path / "hf3", tmp_path / "stp3", kwargs={"repo_id": "nobody/nothing"})
    assert missing["rc"] == 3 and "nobody/nothing" in missing["message"] and "STP_HUB_REPO_ID" in missing["message"]
    badrev = _run(hub, tmp_path / "hf4", tmp_path / "stp4", kwargs={"revision": "v9"})
    assert badrev["rc"] == 3 and "v9" in badrev["message"]


@pytest.mark.slow
def test_hf_hub_prefix_loads_stp_hub_format(hub, tmp_path, vitb_files):
    import stp_hub

    out_dir = stp_hub.convert(vitb_files["encoder"], tmp_path / "conv")
    hub.add_repo("me/stp-finetuned", {p.name: p for p in out_dir.iterdir()})
    code = textwrap.dedent("""
        import json, torch, stp_hub
        enc = stp_hub.load_stp("hf-hub:me/stp-finetuned")
        torch.manual_seed(0)
        with torch.no_grad():
            print(json.dumps({"cls": enc(torch.randn(1, 3, 224, 224))[0, :8].tolist(), "name": enc.model_name}))
    """)
    proc = run_hf_client(code, hub, tmp_path / "hf", extra_env={"STP_HUB_CACHE": str(tmp_path / "stp")})
    assert proc.returncode == 0, proc.stderr[-2000:]
    got = json.loads(proc.stdout.strip().splitlines()[-1])
    ref = _run(hub, tmp_path / "hf", tmp_path / "stp")
    assert got["cls"] == ref["cls"] and got["name"] == "vit-b16"


@pytest.mark.slow
def test_force_download_reaches_huggingface_hub(hub, tmp_path):
    """``from_pretrained`` is the mixin's own, and ``force_download`` goes through to ``hf_hub_download``."""
    import stp_hub
    from tests.kit.published import TINY, random_state_dict, write_encoder_pth

    sd = random_state_dict(
        "encoder", seed=51, embed_dim=TINY["embed_dim"], depth=TINY["depth"], num_heads=TINY["num_heads"]
    )
    out_dir = stp_hub.convert(
        write_encoder_pth(tmp_path / "tiny.pth", sd, num_heads=TINY["num_heads"]), tmp_path / "conv"
    )
    hub.add_repo("me/tiny", {p.name: p for p in out_dir.iterdir()})
    code = textwrap.dedent("""
        import json, stp_hub
        assert "from_pretrained" not in vars(stp_hub.STPEncoder)  # huggingface_hub's public method, not ours
        a = stp_hub.STPEncoder.from_pretrained("me/tiny")
        b = stp_hub.STPEncoder.from_pretrained("me/tiny", force_download=True)
        c = stp_hub.load_stp("hf-hub:me/tiny", force_download=True)
        same = all((x == y).all().item() for x, y in zip(a.state_dict().values(), b.state_dict().values()))
        print(json.dumps({"same": same, "source": c.source_info["source"], "dim": a.embed_dim}))
    """)
    proc = run_hf_client(code, hub, tmp_path / "hf", extra_env={"STP_HUB_CACHE": str(tmp_path / "stp")})
    assert proc.returncode == 0, proc.stderr[-2000:]
    got = json.loads(proc.stdout.strip().splitlines()[-1])
    assert got == {"same": True, "source": "hf-hub:me/tiny", "dim": TINY["embed_dim"]}
    weights = [p for p in _downloads(hub) if p.endswith("me/tiny/resolve/main/model.safetensors")]
    assert len(weights) == 3, hub.requests  # once, then once more for each force_download=True
