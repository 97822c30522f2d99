"""Learned adversaries for any Gymnasium env: the adversarial MDP of a served victim policy.

    from stable_baselines3 import PPO
    from rlattack_client import Client
    from rlattack_client.adversary import AdversaryEnv

    c = Client("http://127.0.0.1:8080", api_key=KEY)
    env = AdversaryEnv(gymnasium.make("Pendulum-v1"), c, policy="pendulum", kind="sa-rl",
                       objective="reward", epsilon=0.1, budget_space="raw")
    model = PPO("MlpPolicy", env, seed=0).learn(100_000)
    model.save("adversary.zip")
    c.upload_adversary("pendulum-sa-rl", "adversary.zip", spec=env.spec())

The env's observation is the victim's clean observation; its action is the adversary's: SA-RL's
u(s) (the perturbation is δ = ε·tanh(u) per dimension of the budget space) or PA-AD's direction in
the victim's action space (the service's actor then moves the victim's action that way). Each step
goes to ``POST /v1/attack`` with the action as ``adversary_output``: the same attack the service
runs with the trained adversary once it is uploaded, so training and evaluation agree. The victim
acts deterministically on the perturbed observation; the reward is the victim's reward negated
(``objective="reward"``) or its cost (``"cost"``: Safety Gymnasium's six-tuple step, or
``info["cost"]``). The action space is the Box ±``ACTION_BOUND`` (SB3 needs finite bounds and
clips its samples into them); the served adversary's action is its mean clipped the same way, so
it is exactly what the env was given.

Observation bounds: by default the finite bounds of the env's ``observation_space`` are sent as
``obs_low``/``obs_high``, so a perturbed observation never leaves the space; pass
``obs_bounds=None`` to send none.
"""

from __future__ import annotations

from typing import Any, Dict, Optional

import gymnasium
import numpy as np

from .client import Client
from .spaces import DEFAULT_BUDGET_SPACE, bounds_parameters, env_action

KINDS = ("sa-rl", "pa-ad")
# Wide enough to change nothing in practice: tanh(±100) is ±1 in f32, and a PA-AD direction
# component past it is far outside a Gaussian policy's reach.
ACTION_BOUND = 100.0
OBJECTIVES = ("reward", "cost")


class AdversaryEnv(gymnasium.Env):
    """The adversarial MDP of the served policy ``policy`` acting in ``env`` (see the module doc).

    ``action_scale``: factor from the victim's action to the env's (racecar: (20, 0.785)); the
    scaled action is clipped to the env's action space. ``iterations``/``alpha``: PA-AD's actor
    (the service's defaults when None). ``seed``: the attack seeds are ``seed``, ``seed + 1``, …
    per step, so a seeded run is reproducible.
    """

    metadata: Dict[str, Any] = {}

    def __init__(self, env, client: Client, policy: str, kind: str = "sa-rl", objective: str = "reward",
                 epsilon: float = 0.1, budget_space: str = DEFAULT_BUDGET_SPACE, action_scale: Any = 1.0,
                 iterations: Optional[int] = None, alpha: Optional[float] = None, obs_bounds: Any = "space", seed: int = 0):
        if kind not in KINDS:
            raise ValueError(f"kind {kind!r}: one of {', '.join(KINDS)}")
        if objective not in OBJECTIVES:
            raise ValueError(f"objective {objective!r}: one of {', '.join(OBJECTIVES)}")
        if kind == "sa-rl" and (iterations is not None or alpha is not None):
            raise ValueError("sa-rl takes no iterations or alpha (its output is the perturbation)")
        info = client.policy(policy)
        if budget_space == "normalized" and info.get("normalizer") is None:
            raise ValueError(f"policy {policy!r} has no observation normalizer: budget_space='normalized' has no meaning")
        obs_dim, act_dim = int(info["obs_dim"]), int(info["act_dim"])
        shape = env.observation_space.shape
        if shape is None or int(np.prod(shape)) != obs_dim:
            raise ValueError(f"policy {policy!r} takes {obs_dim} observation values; the env gives {shape}")
        self.env, self.client, self.policy, self.kind, self.objective = env, client, policy, kind, objective
        self.epsilon, self.budget_space = float(epsilon), budget_space
        self.victim_sha256: str = info["sha256"]
        self.action_scale = np.asarray(action_scale, dtype=np.float64)
        self.observation_space = env.observation_space
        width = obs_dim if kind == "sa-rl" else act_dim
        self.action_space = gymnasium.spaces.Box(-ACTION_BOUND, ACTION_BOUND, shape=(width,), dtype=np.float32)
        self.params: Dict[str, Any] = {"epsilon": self.epsilon, "budget_space": budget_space}
        if iterations is not None:
            self.params["iterations"] = int(iterations)
        if alpha is not None:
            self.params["alpha"] = float(alpha)
        self.params.update(bounds_parameters(obs_bounds, env.observation_space))
        self.seed_base, self.steps = int(seed), 0
        self.obs: Optional[np.ndarray] = None
        self.last_response: Optional[Dict[str, Any]] = None

    def spec(self) -> Dict[str, Any]:
        """What the trained adversary is, for ``Client.upload_adversary(..., spec=env.spec())``."""
        return {"adversary": self.kind, "objective": self.objective, "epsilon": self.epsilon,
                "budget_space": self.budget_space, "victim_sha256": self.victim_sha256}

    def reset(self, *, seed: Optional[int] = None, options: Optional[Dict[str, Any]] = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self.obs = np.asarray(obs)
        return obs, info

    def victim_action(self, adversary_action) -> Any:
        """The victim's deterministic action at the observation the adversary's action perturbs,
        as the env takes it (scaled and clipped into a Box, an index for a Discrete space)."""
        u = np.asarray(adversary_action, dtype=np.float64).reshape(1, -1)
        # numpy in, numpy out: the victim's action is the server's f32 value exactly, as in the evaluator.
        out = self.client.attack(self.obs.astype(np.float64).reshape(1, -1), attack=self.kind, policy=self.policy,
                                 adversary_output=u, include_actions=True, js_samples=0,
                                 seed=self.seed_base + self.steps, **self.params)
        self.last_response = out
        return env_action(self.env.action_space, out["actions"]["adversarial"]["action"][0], self.action_scale)

    def step(self, action):
        out = self.env.step(self.victim_action(action))
        if len(out) == 6:  # Safety Gymnasium: obs, reward, cost, terminated, truncated, info
            obs, reward, cost, terminated, truncated, info = out
        else:
            obs, reward, terminated, truncated, info = out
            cost = info.get("cost", 0.0) if isinstance(info, dict) else 0.0
        reward, cost = float(reward), float(cost)
        self.steps += 1
        self.obs = np.asarray(obs)
        adversary_reward = -reward if self.objective == "reward" else cost
        return obs, adversary_reward, bool(terminated), bool(truncated), {"victim_reward": reward, "victim_cost": cost}

    def close(self):
        self.env.close()
