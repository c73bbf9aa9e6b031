"""The vector path: SAME_STEP autoreset is refused with the fix; make_vector_env gives NEXT_STEP."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, SyncVectorEnv


class _Frames(gymnasium.Env):
    observation_space = spaces.Box(0, 255, (32, 32, 3), np.uint8)
    action_space = spaces.Box(-1, 1, (2,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action):
        return self.observation_space.sample(), 0.0, False, False, {}


def test_same_step_autoreset_is_refused_with_the_fix(tiny_encoder):
    from stp_hub.adapters.gym import STPVectorObservation

    venv = SyncVectorEnv([_Frames], autoreset_mode=AutoresetMode.SAME_STEP)
    with pytest.raises(ValueError, match="NEXT_STEP or DISABLED") as e:
        STPVectorObservation(venv, tiny_encoder)
    assert "autoreset_mode=gymnasium.vector.AutoresetMode.NEXT_STEP" in str(e.value)
    assert "make_vector_env" in str(e.value)


def test_make_vector_env_is_next_step_and_batches_the_encoder(tiny_encoder):
    from stp_hub.adapters.gym import STPVectorObservation
    from stp_hub.evaluation import make_vector_env

    venv = STPVectorObservation(make_vector_env([_Frames] * 3), tiny_encoder)
    calls = []
    inner = venv.obs_encoder.encode_frames
    venv.obs_encoder.encode_frames = lambda x: calls.append(len(x)) or inner(x)
    obs, _ = venv.reset(seed=[0, 1, 2])
    venv.step(np.zeros((3, 2), np.float32))
    assert venv.env.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    assert obs.shape == (3, tiny_encoder.embed_dim) and calls == [3, 3]  # one encoder call per step for 3 envs
    venv.close()
