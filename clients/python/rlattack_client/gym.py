"""Gymnasium wrappers that attack every observation through ``POST /v1/attack``.

    import gymnasium as gym
    from rlattack_client import Client
    from rlattack_client.gym import AttackWrapper

    env = AttackWrapper(gym.make("Pendulum-v1"), Client(URL), policy="pendulum",
                        attack="dapgd", epsilon=0.1, iterations=50)
    obs, info = env.reset(seed=0)        # obs is the adversarial observation
    info["rlattack"]                     # the clean observation, actions and diagnostics

``attack="none"`` gives the clean run through the same path. ``VectorAttackWrapper`` does the same
for a vector env, attacking all sub-environments' observations in one request. Requests carry
``include_actions``, so the policy's action on the adversarial observation comes back with it
(``last_actions``): an evaluation needs no second call.

Needs ``gymnasium`` and ``numpy`` (``pip install "rlattack-client[gym]"``); the vector wrapper needs
gymnasium ≥ 1.0 (on 0.28/0.29, the version safety-gymnasium 1.0.0 pins, it raises when built). A Safety
Gymnasium env steps with six values: convert it first with
``safety_gymnasium.wrappers.SafetyGymnasium2Gymnasium`` (the cost goes into ``info["cost"]``).
"""

from __future__ import annotations

from typing import Any, Dict, List, Optional

import gymnasium
import numpy as np

from .client import Client


class _Attacker:
    """The request side both wrappers share: one attack request per step, seeded by the step."""

    def __init__(self, client: Client, policy: Optional[str], attack: str, seed: int, **parameters: Any):
        self.client = client
        self.policy = policy
        self.attack = attack
        self.parameters = {k: v for k, v in parameters.items() if v is not None}
        self.seed = seed
        self.step = 0
        self.last: Optional[Dict[str, Any]] = None

    def __call__(self, rows: np.ndarray) -> np.ndarray:
        out = self.client.attack(
            [[float(v) for v in r] for r in rows], attack=self.attack, policy=self.policy,
            seed=(self.seed * 1_000_003 + self.step) % (2 ** 63), include_actions=True, js_samples=0,
            **self.parameters,
        )
        self.step += 1
        self.last = out
        return np.asarray(out["adversarial_observations"], dtype=rows.dtype)

    def actions(self) -> List[List[float]]:
        """The policy's deterministic actions on the last adversarial observations."""
        if self.last is None:
            raise RuntimeError("no observation has been attacked yet")
        return [a["action"] for a in self.last["actions"]["adversarial"]]


class AttackWrapper(gymnasium.ObservationWrapper):
    """Replaces each observation by its adversarial version (``attack``, ``epsilon``, ... are the
    request's parameters, as ``Client.attack`` takes them)."""

    def __init__(self, env: gymnasium.Env, client: Client, policy: Optional[str] = None, attack: str = "dapgd",
                 seed: int = 0, **parameters: Any):
        super().__init__(env)
        self.attacker = _Attacker(client, policy, attack, seed, **parameters)

    def observation(self, observation):
        # The engine computes in f32: back in the observation's own dtype, `none` is the identity.
        dtype = np.asarray(observation).dtype
        flat = np.asarray(observation, dtype=np.float64).reshape(1, -1)
        return self.attacker(flat)[0].reshape(np.shape(observation)).astype(dtype)

    @property
    def last_actions(self) -> List[float]:
        """The policy's deterministic action on the last adversarial observation."""
        return self.attacker.actions()[0]

    @property
    def last_response(self) -> Optional[Dict[str, Any]]:
        return self.attacker.last


# gymnasium ≥ 1.0 has the vector observation wrapper; 0.28/0.29 do not (only their experimental API).
_VectorObservationWrapper = getattr(gymnasium.vector, "VectorObservationWrapper", None)


if _VectorObservationWrapper is not None:

    class VectorAttackWrapper(_VectorObservationWrapper):
        """The vector-env version: every sub-environment's observation in one request."""

        def __init__(self, env, client: Client, policy: Optional[str] = None, attack: str = "dapgd", seed: int = 0,
                     **parameters: Any):
            super().__init__(env)
            self.attacker = _Attacker(client, policy, attack, seed, **parameters)

        def observations(self, observations):
            dtype = np.asarray(observations).dtype
            rows = np.asarray(observations, dtype=np.float64).reshape(len(observations), -1)
            return self.attacker(rows).reshape(np.shape(observations)).astype(dtype)

        @property
        def last_actions(self) -> List[List[float]]:
            return self.attacker.actions()

else:

    class VectorAttackWrapper:  # type: ignore[no-redef]
        """Unavailable: this gymnasium has no vector observation wrapper (it needs gymnasium ≥ 1.0)."""

        def __init__(self, *args: Any, **kwargs: Any):
            raise RuntimeError(f"VectorAttackWrapper needs gymnasium >= 1.0 (this is {gymnasium.__version__})")
