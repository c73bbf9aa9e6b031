"""act_stp and diffusion_stp through LeRobot's own entry points, in the plugin's venv.

Every LeRobot step is a real subprocess of the LeRobot venv (``lerobot-train``, ``lerobot-eval``,
``python scripts/...``) on LeRobotDatasets created here (image and video storage), with a tiny
random STP encoder saved as an stp_hub folder. Three training runs are shared by the tests:

- ``act``: act_stp, image storage, frozen encoder referenced from its source (the default);
- ``diffusion``: diffusion_stp, video storage, frozen, ``save_frozen_encoder`` (so the encoder as it
  was after training can be compared with its source);
- ``act_trainable``: act_stp, video storage, ``trainable`` (the fine-tuned encoder is saved).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from types import SimpleNamespace

import pytest

from tests.kit.published import TINY, count_params, layout_shapes, random_state_dict, write_encoder_pth

from .conftest import losses

pytestmark = pytest.mark.slow

STEPS = 30
ACT_SMALL = [
    "--policy.dim_model=64",
    "--policy.dim_feedforward=128",
    "--policy.n_heads=4",
    "--policy.n_encoder_layers=2",
    "--policy.chunk_size=10",
    "--policy.n_action_steps=10",
    "--policy.use_vae=false",
    "--policy.optimizer_lr=1e-3",
]
DIFFUSION_SMALL = [
    "--policy.down_dims=[32,64]",
    "--policy.horizon=8",
    "--policy.n_action_steps=4",
    "--policy.num_inference_steps=5",
    "--policy.diffusion_step_embed_dim=32",
    "--policy.spatial_softmax_num_keypoints=8",
    "--policy.optimizer_lr=1e-3",
]


def _tiny_encoder(folder: Path, seed: int) -> Path:
    import stp_hub

    sd = random_state_dict("encoder", seed=seed, **TINY)
    enc = stp_hub.load_stp(write_encoder_pth(folder.with_suffix(".pth"), sd))
    return stp_hub.save_pretrained(enc, folder)


@pytest.fixture(scope="module")
def toy(lerobot_venv, tmp_path_factory):
    w = tmp_path_factory.mktemp("lerobot_toy")
    ns = SimpleNamespace(work=w, encoder=_tiny_encoder(w / "stp_tiny", 3), other=_tiny_encoder(w / "stp_other", 4))
    for storage in ("image", "video"):
        root = w / f"ds_{storage}"
        lerobot_venv.script("make_dataset.py", root, f"local/toy_{storage}", storage)
        setattr(ns, storage, SimpleNamespace(root=root, repo_id=f"local/toy_{storage}"))
    return ns


def _train(venv, toy, name: str, policy_type: str, storage: str, steps: int, extra) -> SimpleNamespace:
    ds = getattr(toy, storage)
    out = toy.work / f"train_{name}"
    proc = venv.run(
        [
            "lerobot-train",
            f"--policy.type={policy_type}",
            f"--policy.stp_model={toy.encoder}",
            f"--dataset.repo_id={ds.repo_id}",
            f"--dataset.root={ds.root}",
            "--policy.device=cpu",
            "--policy.push_to_hub=false",
            f"--steps={steps}",
            "--batch_size=8",
            "--log_freq=1",
            f"--save_freq={steps}",
            f"--output_dir={out}",
            "--num_workers=0",
            "--seed=1",
            *extra,
        ],
        timeout=600,
    )
    pretrained = out / "checkpoints" / f"{steps:06d}" / "pretrained_model"
    (out / "train.log").write_text(proc.stdout + proc.stderr)
    return SimpleNamespace(dir=pretrained, losses=losses(proc.stdout + proc.stderr), ds=ds, log=proc.stderr)


@pytest.fixture(scope="module")
def act(lerobot_venv, toy):
    return _train(lerobot_venv, toy, "act", "act_stp", "image", STEPS, ACT_SMALL)


@pytest.fixture(scope="module")
def diffusion(lerobot_venv, toy):
    return _train(
        lerobot_venv,
        toy,
        "diffusion",
        "diffusion_stp",
        "video",
        STEPS,
        [*DIFFUSION_SMALL, "--policy.save_frozen_encoder=true"],
    )


@pytest.fixture(scope="module")
def act_trainable(lerobot_venv, toy):
    return _train(
        lerobot_venv,
        toy,
        "act_trainable",
        "act_stp",
        "video",
        3,
        [*ACT_SMALL, "--policy.trainable=true", "--policy.optimizer_lr_backbone=1e-3"],
    )


def _check(venv, toy, run, *extra) -> dict:
    out = run.dir.parent / "check.json"
    venv.script("check_policy.py", run.dir, run.ds.root, run.ds.repo_id, out, *extra)
    return json.loads(out.read_text())


def _assert_learns(run, factor: float) -> None:
    assert len(run.losses) == STEPS, run.log[-3000:]
    assert all(math.isfinite(v) for v in run.losses), run.losses
    first, last = sum(run.losses[:5]) / 5, sum(run.losses[-5:]) / 5
    assert last < factor * first, f"loss did not fall: first 5 {run.losses[:5]}, last 5 {run.losses[-5:]}"


def test_lerobot_train_act_stp_learns(act):
    _assert_learns(act, 0.8)


def test_lerobot_train_diffusion_stp_learns(diffusion):
    _assert_learns(diffusion, 0.9)


@pytest.mark.parametrize("which", ["act", "diffusion"])
def test_reload_is_bit_identical(lerobot_venv, toy, request, which):
    run = request.getfixturevalue(which)
    r = _check(lerobot_venv, toy, run)
    assert r["type"] == {"act": "act_stp", "diffusion": "diffusion_stp"}[which]
    assert r["resnets_built"] == 0, "building the policy constructed a ResNet"
    assert r["reload_state_equal"], "from_pretrained and make_policy gave different state dicts"
    assert r["reload_actions_equal"] and r["rollout_steps"] >= 8, "different actions for the same observations"
    assert r["actions_finite"]
    assert r["file_matches_reload"], "model.safetensors differs from the reloaded policy"
    assert r["encoder_frozen"]
    # the encoder the policy runs is its source's, and that source has the recorded content hash
    assert r["encoder_equals_source"]
    assert r["recorded_sha256"] == r["encoder_source_sha256"]


def test_frozen_encoder_unchanged_by_training(lerobot_venv, toy, diffusion):
    """save_frozen_encoder writes the encoder as it was after lerobot-train's steps: it is the source's."""
    r = _check(lerobot_venv, toy, diffusion, "--stored-encoder", diffusion.dir)
    assert r["file_meta"]["stp_encoder"] == "stored"
    assert r["stored_encoder_tensors"] == r["encoder_keys"] > 0
    assert r["stored_encoder_equals_source"], "training changed the frozen encoder"


def test_frozen_checkpoint_holds_no_encoder(lerobot_venv, toy, act, act_trainable):
    r = _check(lerobot_venv, toy, act, "--stored-encoder", act_trainable.dir)
    assert r["file_meta"]["stp_encoder"] == "referenced" and r["file_encoder_tensors"] == []
    assert r["file_meta"]["stp_sha256"] == r["recorded_sha256"]
    # the fine-tuned run stores its fp32 encoder: the files differ by the encoder's bytes (+ header)
    assert r["stored_encoder_tensors"] == r["encoder_keys"]
    tiny_elems = count_params(layout_shapes("encoder", **TINY))
    assert r["stored_encoder_bytes"] == 4 * tiny_elems
    saved = r["stored_file_bytes"] - r["file_bytes"]
    assert abs(saved - r["stored_encoder_bytes"]) < 16_000, (saved, r["stored_encoder_bytes"])
    # for ViT-B the same rule leaves out 4 bytes x the published encoder layout's elements
    vitb_mb = 4 * count_params(layout_shapes("encoder")) / 1e6
    assert 330 < vitb_mb < 350, vitb_mb
    print(
        f"\nfrozen checkpoint: {r['file_bytes']} B; with the encoder: {r['stored_file_bytes']} B "
        f"(tiny encoder {r['stored_encoder_bytes']} B); ViT-B encoder left out: {vitb_mb:.1f} MB"
    )


def test_trainable_encoder_is_saved_and_reloads(lerobot_venv, toy, act_trainable):
    r = _check(lerobot_venv, toy, act_trainable)
    assert r["file_meta"]["stp_encoder"] == "stored"
    assert len(r["file_encoder_tensors"]) == r["encoder_keys"]
    assert r["reload_state_equal"] and r["reload_actions_equal"] and r["file_matches_reload"]
    assert not r["encoder_equals_source"], "the fine-tuned encoder should differ from its source after training"


def test_lerobot_eval_on_pusht(lerobot_venv, toy, act):
    """gym-pusht installs from pip and renders headless (pygame, SDL dummy driver)."""
    out = toy.work / "eval_act"
    lerobot_venv.run(
        [
            "lerobot-eval",
            f"--policy.path={act.dir}",
            "--env.type=pusht",
            "--env.episode_length=15",
            "--eval.n_episodes=1",
            "--eval.batch_size=1",
            "--policy.device=cpu",
            f"--output_dir={out}",
        ],
        timeout=300,
    )
    info = json.loads((out / "eval_info.json").read_text())
    overall = info.get("overall") or info.get("aggregated") or info
    assert overall["n_episodes"] == 1
    assert math.isfinite(overall["avg_sum_reward"])
    assert list(out.glob("videos/**/*.mp4")), "lerobot-eval wrote no rollout video"


def test_errors_and_normalisation(lerobot_venv, toy, act):
    out = toy.work / "errors.json"
    lerobot_venv.script("check_errors.py", act.dir, toy.other, act.ds.root, act.ds.repo_id, toy.work, out)
    r = json.loads(out.read_text())

    def err(case, kind, *words):
        got = r[case]
        assert got["error"] == kind, (case, got)
        assert "STPHubError" in got["mro"] and "ValueError" in got["mro"], got["mro"]
        for w in words:
            assert w in got["message"], (case, w, got["message"])

    err("camera_not_multiple", "STPPolicyConfigError", "100x120", "--policy.resize='[96, 128]'", "`resize`")
    assert r["camera_resize_fixes_it"]["error"] is None, r["camera_resize_fixes_it"]
    err("bad_resize", "STPPolicyConfigError", "[90, 96]", "--policy.resize")
    err("diffusion_crop_not_multiple", "STPPolicyConfigError", "84x84", "`crop_shape`", "--policy.resize='[80, 80]'")
    err("bad_dtype", "STPPolicyConfigError", "stp_dtype")
    err("visual_mean_std_config", "STPPolicyConfigError", "normalization_mapping['VISUAL']", "IDENTITY")
    err("visual_mean_std_processor", "STPPolicyConfigError", "normalization_mapping['VISUAL']")
    err("tampered_hash_from_pretrained", "EncoderMismatchError", "stp_sha256", "0000000000000000")
    err("tampered_hash_make_policy", "EncoderMismatchError", "stp_sha256")
    err("other_encoder", "EncoderMismatchError", str(toy.other))
    n = r["normalisation"]
    # the dataset's own camera stats are far from ImageNet's; STP still gets exactly its data config
    assert abs(n["dataset_camera_mean"][0] - 0.485) > 0.1
    assert n["processor_leaves_image"]
    assert n["recorded_mean"] == pytest.approx(n["encoder_mean"]) and n["recorded_std"] == pytest.approx(
        n["encoder_std"]
    )
    tol = 0.0 if n["encoder_dtype"] == "torch.float32" else 1e-2 * n["reference_scale"]
    assert n["max_abs_diff_vs_reference"] <= tol, n
