"""What a Gymnasium space says about the observations an attack may produce (numpy needed)."""

from __future__ import annotations

from typing import Any, Dict, Optional

import numpy as np

#: The budget space of the wrappers, the adversary env and the evaluator unless told otherwise:
#: ε in the observation's own units (the server's default too).
DEFAULT_BUDGET_SPACE = "raw"


def space_bounds(space) -> Optional[Dict[str, Any]]:
    """``obs_low``/``obs_high`` from a Box's bounds, or None when it has no finite bound (infinite
    bounds become ±f32 max: the engine clips in f32, and JSON has no infinity)."""
    if not hasattr(space, "low"):
        return None
    low = np.asarray(space.low, dtype=np.float64).ravel()
    high = np.asarray(space.high, dtype=np.float64).ravel()
    if not (np.isfinite(low).any() or np.isfinite(high).any()):
        return None
    big = float(np.finfo(np.float32).max)
    return {"obs_low": np.nan_to_num(low, neginf=-big).tolist(), "obs_high": np.nan_to_num(high, posinf=big).tolist()}


def bounds_parameters(obs_bounds: Any, space) -> Dict[str, Any]:
    """The request's ``obs_low``/``obs_high`` for an ``obs_bounds`` option: ``"space"`` (the
    default everywhere) takes them from ``space``; None sends none; a dict is sent as given."""
    if obs_bounds == "space":
        return space_bounds(space) or {}
    if obs_bounds is None:
        return {}
    if isinstance(obs_bounds, dict) and set(obs_bounds) <= {"obs_low", "obs_high"}:
        return dict(obs_bounds)
    raise ValueError(f"obs_bounds: 'space', None or a dict with obs_low/obs_high, got {obs_bounds!r}")


def env_action(space, action, scale) -> Any:
    """The env's action from the policy's deterministic one: a Box's is the action times ``scale``,
    clipped into the box; a Discrete's is the policy's index (the argmax) from the space's
    ``start``, unscaled."""
    a = np.asarray(action, dtype=np.float64).ravel()
    if hasattr(space, "n"):
        return int(a[0]) + int(getattr(space, "start", 0))
    a = a * scale
    return np.clip(a, space.low, space.high) if hasattr(space, "low") else a


def action_size(space) -> int:
    """How many outputs a policy needs for this action space: a Discrete's number of actions (the
    categorical logits), a Box's number of values."""
    if hasattr(space, "n"):
        return int(space.n)
    shape = getattr(space, "shape", None)
    return int(np.prod(shape)) if shape else 1
