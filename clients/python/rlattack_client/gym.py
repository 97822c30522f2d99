"""Gymnasium wrappers that attack every observation through ``POST /v1/attack``.

    import gymnasium as gym
    from rlattack_client import Client
    from rlattack_client.gym import AttackWrapper

    env = AttackWrapper(gym.make("Pendulum-v1"), Client(URL), policy="pendulum",
                        attack="dapgd", epsilon=0.1, iterations=50)
    obs, info = env.reset(seed=0)        # obs is the adversarial observation
    env.last_response                    # the answer: diagnostics, clean and adversarial actions

``attack="none"`` gives the clean run through the same path: parameters the chosen attack does
not take (``iterations`` for ``none`` or ``fgsm``, as the server's catalogue says) are not sent,
with a warning. ``VectorAttackWrapper`` does the same for a vector env, attacking all
sub-environments' observations in one request (over the binary encoding once the batch is large).
Requests carry ``include_actions``, so the policy's action on the adversarial observation comes
back with it (``last_actions``): an evaluation needs no second call.

Defaults, the same in the evaluator (``python -m rlattack_client.eval``):
- ``budget_space="raw"``: ε is in the observation's own units, as the env gives it. ``"normalized"``
  means ε in the policy network's input units (ε·std of the policy's normalizer per dimension), as
  the paper attacked, and needs a policy with a normalizer.
- ``obs_bounds="space"``: the finite bounds of the env's ``observation_space`` are sent as
  ``obs_low``/``obs_high``, so an adversarial observation never leaves the space (Pendulum's
  cos θ stays within [-1, 1]). ``obs_bounds=None`` sends none, a dict sends its own.

Needs ``gymnasium`` and ``numpy`` (``pip install "rlattack-client[gym]"``); the vector wrapper needs
gymnasium ≥ 1.0 (on 0.28/0.29, the version safety-gymnasium 1.0.0 pins, it raises when built). A Safety
Gymnasium env steps with six values: convert it first with
``safety_gymnasium.wrappers.SafetyGymnasium2Gymnasium`` (the cost goes into ``info["cost"]``).
"""

from __future__ import annotations

import warnings
from typing import Any, Dict, Optional

import gymnasium
import numpy as np

from .client import Client
from .spaces import DEFAULT_BUDGET_SPACE, bounds_parameters


class _Attacker:
    """The request side both wrappers share: one attack request per step, seeded by the step."""

    def __init__(self, client: Client, policy: Optional[str], attack: str, seed: int, space, obs_bounds: Any,
                 **parameters: Any):
        self.client = client
        self.policy = policy
        self.attack = attack
        params = {k: v for k, v in parameters.items() if v is not None}
        params.setdefault("budget_space", DEFAULT_BUDGET_SPACE)
        params.update(bounds_parameters(obs_bounds, space))
        self.parameters, self.dropped = client.applicable(attack, params)
        if self.dropped:
            warnings.warn(f"{', '.join(sorted(self.dropped))}: not taken by attack {attack!r} (the server's catalogue), not sent",
                          stacklevel=3)
        self.seed = seed
        self.step = 0
        self.last: Optional[Dict[str, Any]] = None

    def __call__(self, rows: np.ndarray) -> np.ndarray:
        out = self.client.attack(rows, attack=self.attack, policy=self.policy,
                                 seed=(self.seed * 1_000_003 + self.step) % (2 ** 63), include_actions=True, js_samples=0,
                                 **self.parameters)
        self.step += 1
        self.last = out
        return out["adversarial_observations"]

    def actions(self) -> np.ndarray:
        """The policy's deterministic actions on the last adversarial observations, [rows, k]."""
        if self.last is None:
            raise RuntimeError("no observation has been attacked yet")
        return self.last["actions"]["adversarial"]["action"]


class AttackWrapper(gymnasium.ObservationWrapper):
    """Replaces each observation by its adversarial version (``attack``, ``epsilon``, ... are the
    request's parameters, as ``Client.attack`` takes them; ``budget_space`` and ``obs_bounds`` as
    in the module doc)."""

    def __init__(self, env: gymnasium.Env, client: Client, policy: Optional[str] = None, attack: str = "dapgd",
                 seed: int = 0, obs_bounds: Any = "space", **parameters: Any):
        super().__init__(env)
        self.attacker = _Attacker(client, policy, attack, seed, env.observation_space, obs_bounds, **parameters)

    def observation(self, observation):
        # The engine computes in f32: back in the observation's own dtype, `none` is the identity.
        dtype = np.asarray(observation).dtype
        flat = np.asarray(observation, dtype=np.float64).reshape(1, -1)
        return self.attacker(flat)[0].reshape(np.shape(observation)).astype(dtype)

    @property
    def last_actions(self) -> np.ndarray:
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
                     obs_bounds: Any = "space", **parameters: Any):
            super().__init__(env)
            self.attacker = _Attacker(client, policy, attack, seed, env.single_observation_space, obs_bounds, **parameters)

        def observations(self, observations):
            dtype = np.asarray(observations).dtype
            rows = np.asarray(observations, dtype=np.float64).reshape(len(observations), -1)
            return self.attacker(rows).reshape(np.shape(observations)).astype(dtype)

        @property
        def last_actions(self) -> np.ndarray:
            return self.attacker.actions()

else:

    class VectorAttackWrapper:  # type: ignore[no-redef]
        """Unavailable: this gymnasium has no vector observation wrapper (it needs gymnasium ≥ 1.0)."""

        def __init__(self, *args: Any, **kwargs: Any):
            raise RuntimeError(f"VectorAttackWrapper needs gymnasium >= 1.0 (this is {gymnasium.__version__})")
