"""Construction-time errors and the normalisation contract of act_stp / diffusion_stp (LeRobot venv).

``python check_errors.py POLICY_DIR OTHER_ENCODER_DIR DATASET_ROOT REPO_ID WORK_DIR OUT_JSON``

Each case records the exception type and message (or "no error"); the test asserts on them.
"""

from __future__ import annotations

import json
import shutil
import sys
import traceback
from pathlib import Path

import torch
import torch.nn.functional as F
from lerobot.configs import PreTrainedConfig
from lerobot.configs.types import FeatureType, NormalizationMode, PolicyFeature
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.factory import get_policy_class, make_policy, make_pre_post_processors
from lerobot.utils.import_utils import register_third_party_plugins

import stp_hub


def outcome(fn) -> dict:
    try:
        fn()
    except Exception as e:  # noqa: BLE001 - the test judges type and message
        return {"error": type(e).__name__, "mro": [c.__name__ for c in type(e).__mro__], "message": str(e)}
    return {"error": None, "message": "no error"}


def features(h: int, w: int) -> dict:
    return {
        "observation.image": PolicyFeature(type=FeatureType.VISUAL, shape=(3, h, w)),
        "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(2,)),
    }


def out_features() -> dict:
    return {"action": PolicyFeature(type=FeatureType.ACTION, shape=(2,))}


def main() -> None:
    policy_dir, other_enc, ds_root, repo_id, work, out = sys.argv[1:7]
    register_third_party_plugins()
    from lerobot_policy_stp import ACTSTPConfig, DiffusionSTPConfig
    from lerobot_policy_stp.modeling_act_stp import ACTSTPPolicy
    from lerobot_policy_stp.modeling_diffusion_stp import DiffusionSTPPolicy

    work = Path(work)
    cfg0 = PreTrainedConfig.from_pretrained(policy_dir)
    enc_src = cfg0.stp_model
    small = dict(
        dim_model=32,
        dim_feedforward=64,
        chunk_size=4,
        n_action_steps=4,
        n_encoder_layers=1,
        device="cpu",
        stp_model=enc_src,
        push_to_hub=False,
    )
    res: dict = {}

    def act(h, w, **kw):
        return ACTSTPPolicy(
            ACTSTPConfig(input_features=features(h, w), output_features=out_features(), **{**small, **kw})
        )

    res["camera_not_multiple"] = outcome(lambda: act(100, 120))
    res["camera_resize_fixes_it"] = outcome(lambda: act(100, 120, resize=(96, 112)))
    res["bad_resize"] = outcome(lambda: act(96, 96, resize=(90, 96)))
    dsmall = dict(
        down_dims=(16, 32),
        horizon=8,
        n_action_steps=4,
        diffusion_step_embed_dim=16,
        spatial_softmax_num_keypoints=4,
        device="cpu",
        stp_model=enc_src,
        push_to_hub=False,
    )
    res["diffusion_crop_not_multiple"] = outcome(
        lambda: DiffusionSTPPolicy(
            DiffusionSTPConfig(
                input_features=features(96, 96), output_features=out_features(), crop_shape=(84, 84), **dsmall
            )
        )
    )
    res["bad_dtype"] = outcome(lambda: act(96, 96, stp_dtype="float16"))

    wrong_norm = {
        "VISUAL": NormalizationMode.MEAN_STD,
        "STATE": NormalizationMode.MEAN_STD,
        "ACTION": NormalizationMode.MEAN_STD,
    }
    res["visual_mean_std_config"] = outcome(lambda: ACTSTPConfig(normalization_mapping=wrong_norm, **small))

    def processor_after_edit():  # a config edited after construction is caught by the processor factory
        cfg = ACTSTPConfig(input_features=features(96, 96), output_features=out_features(), **small)
        cfg.normalization_mapping = dict(wrong_norm)
        make_pre_post_processors(cfg, dataset_stats=None)

    res["visual_mean_std_processor"] = outcome(processor_after_edit)

    # tampered hash: config.json says another content hash than the encoder at stp_model has
    tampered = work / "tampered"
    shutil.copytree(policy_dir, tampered, dirs_exist_ok=True)
    cfg_json = json.loads((tampered / "config.json").read_text())
    cfg_json["stp_sha256"] = "0" * 64
    (tampered / "config.json").write_text(json.dumps(cfg_json, indent=4))
    cls = get_policy_class(cfg0.type)
    res["tampered_hash_from_pretrained"] = outcome(lambda: cls.from_pretrained(tampered))
    ds = LeRobotDataset(repo_id, root=ds_root)

    def via_make_policy():
        c = PreTrainedConfig.from_pretrained(tampered)
        c.pretrained_path = tampered
        make_policy(c, ds_meta=ds.meta)

    res["tampered_hash_make_policy"] = outcome(via_make_policy)

    # another encoder at the recorded source: same architecture, other weights
    swapped = work / "swapped"
    shutil.copytree(policy_dir, swapped, dirs_exist_ok=True)
    cfg_json = json.loads((swapped / "config.json").read_text())
    cfg_json["stp_model"] = other_enc
    (swapped / "config.json").write_text(json.dumps(cfg_json, indent=4))
    res["other_encoder"] = outcome(lambda: cls.from_pretrained(swapped))

    # normalisation contract: the processor leaves cameras in [0, 1] whatever the dataset's stats, and
    # STP sees them normalised with its own data config (reference: normalise by hand, encode, pool)
    policy = cls.from_pretrained(policy_dir)
    pre, _ = make_pre_post_processors(policy.config, pretrained_path=str(policy_dir))
    frame = ds[0]
    obs = {k: v.unsqueeze(0) for k, v in frame.items() if k.startswith("observation.")}
    x = pre(dict(obs))["observation.image"]
    enc = stp_hub.load_stp(enc_src)
    dc = enc.data_config
    ref_in = (obs["observation.image"] - torch.tensor(dc.mean).view(1, 3, 1, 1)) / torch.tensor(dc.std).view(1, 3, 1, 1)
    features_mod = next(m for m in policy.modules() if type(m).__name__ == "STPFeatureMaps")
    enc = enc.to(features_mod.encoder.dtype)
    with torch.no_grad():
        ref = enc.forward_feature_map(ref_in)
        if policy.config.pool > 1:
            ref = F.avg_pool2d(ref, policy.config.pool, ceil_mode=True, count_include_pad=False)
        got = features_mod(x)["feature_map"]
    cam_stats = ds.meta.stats["observation.image"]
    res["normalisation"] = {
        "dataset_camera_mean": torch.as_tensor(cam_stats["mean"]).flatten().tolist(),
        "processor_leaves_image": bool(torch.equal(x, obs["observation.image"])),
        "recorded_mean": list(policy.config.stp_image_mean),
        "recorded_std": list(policy.config.stp_image_std),
        "encoder_mean": list(dc.mean),
        "encoder_std": list(dc.std),
        "max_abs_diff_vs_reference": float((got - ref.float()).abs().max()),
        "reference_scale": float(ref.float().abs().max()),
        "encoder_dtype": str(features_mod.encoder.dtype),
    }
    Path(out).write_text(json.dumps(res, indent=1))
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    try:
        main()
    except Exception:
        traceback.print_exc()
        sys.exit(1)
