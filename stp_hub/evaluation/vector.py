"""The proprio-only baseline's vector observation (no encoder, no pixels).

The encoder side of the vector path is :class:`~stp_hub.adapters.gym.STPVectorObservation`
(one encoder call per step for all sub-envs); build the vector env with
:func:`~stp_hub.evaluation.rollout.make_vector_env` to get the NEXT_STEP autoreset it needs.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.vector import VectorObservationWrapper
from gymnasium.vector.utils import batch_space


class ProprioObservation(VectorObservationWrapper):
    """``Dict(..., proprio)`` -> the ``(N, P)`` proprio alone (the proprio-only baseline's input)."""

    def __init__(self, env: Any, key: str = "proprio") -> None:
        super().__init__(env)
        self.key = key
        self.single_observation_space = env.single_observation_space[key]
        assert isinstance(self.single_observation_space, spaces.Box)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)

    def observations(self, observations: Any) -> np.ndarray:
        return np.asarray(observations[self.key], dtype=np.float32)


__all__ = ("ProprioObservation",)
