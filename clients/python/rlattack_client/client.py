"""The client: one method per endpoint, JSON in and out, standard library only."""

from __future__ import annotations

import json
import os
import time
import urllib.error
import urllib.parse
import urllib.request
from typing import Any, Dict, List, Optional, Sequence

Rows = Sequence[Sequence[float]]

#: From this many observation values on, numpy observations go over the binary encoding
#: (safetensors both ways: no decimal text to write and parse). Below it JSON is as fast.
BINARY_MIN_VALUES = 16384


def _plain(v: Any) -> Any:
    """JSON-ready: numpy arrays and scalars (any dtype) become lists and Python numbers."""
    if hasattr(v, "tolist") and not isinstance(v, (str, bytes)):
        return v.tolist()
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    return v


def _is_numpy(v: Any) -> bool:
    return type(v).__module__ == "numpy" and hasattr(v, "ndim")


def _rows(observations: Any, field: str) -> List[List[float]]:
    """The rows of a batch: a list of rows, one row (1-D), or a numpy array of any float dtype."""
    rows = _plain(observations)
    if isinstance(rows, (int, float)):
        raise ValueError(f"{field}: expected rows of numbers (or one row), got a single number")
    if rows and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in rows):
        return [rows]
    return rows


def _numpy_rows(observations: Any):
    """(a float 2-D array, whether one 1-D observation came in) from a numpy batch."""
    import numpy as np

    if observations.ndim not in (1, 2):
        raise ValueError(f"observations: expected a 2-D array [rows, obs_dim] or one 1-D observation, got shape {observations.shape}")
    rows = observations.reshape(1, -1) if observations.ndim == 1 else observations
    if rows.dtype not in (np.float32, np.float64):
        rows = rows.astype(np.float64)  # integers, bools, float16: the server takes f32 or f64
    return rows, observations.ndim == 1


def _array_answer(resp: Dict[str, Any], one_row: bool) -> Dict[str, Any]:
    """A JSON attack answer in the shape of the binary one (numpy arrays): what numpy callers get
    whichever encoding carried it; a 1-D observation gives 1-D adversarial observations."""
    import numpy as np

    out = dict(resp)
    adv = out["adversarial_observations"]
    if not hasattr(adv, "dtype"):
        adv = np.asarray(adv, dtype=np.float32)
        diag = dict(out["diagnostics"])
        per = diag.get("per_observation", [])
        if isinstance(per, list):
            # Diagnostics a row did not compute are null in JSON and absent from the binary answer.
            names = [n for n in (per[0] if per else {}) if any(p.get(n) is not None for p in per)]
            diag["per_observation"] = {n: np.asarray([p[n] for p in per], dtype=np.uint32 if n == "nan_gradients" else np.float64)
                                       for n in names}
        out["diagnostics"] = diag
        if isinstance(out.get("actions"), dict):
            # Only the parts the policy has (a categorical one has probabilities, no mean or std),
            # as the binary answer carries only those tensors.
            out["actions"] = {side: {part: np.asarray([a[part] for a in rows], dtype=np.float32)
                                     for part, v in (rows[0] if rows else {}).items() if v is not None}
                              for side, rows in out["actions"].items()}
    out["adversarial_observations"] = adv[0] if one_row else adv
    return out


class ApiError(Exception):
    """A non-2xx answer: ``status``, ``error_type``, ``field`` and ``message`` from the body."""

    def __init__(self, status: int, body: Dict[str, Any], retry_after: Optional[float] = None):
        self.status = status
        self.body = body
        self.error_type: str = body.get("error_type", "unknown")
        self.field: Optional[str] = body.get("field")
        self.message: str = body.get("error", "")
        self.retry_after = retry_after
        super().__init__(f"HTTP {status} {self.error_type}: {self.message}")


class Client:
    """Talks to one rlattack server.

    ``api_key`` is sent as ``Authorization: Bearer KEY`` (only PUT/DELETE need it).
    ``retries`` re-sends a request answered 429 after its ``Retry-After`` (0: raise at once).
    """

    def __init__(self, base_url: str = "http://127.0.0.1:8080", api_key: Optional[str] = None,
                 timeout: float = 60.0, retries: int = 0):
        self.base_url = base_url.rstrip("/")
        self.api_key = api_key
        self.timeout = timeout
        self.retries = retries

    # -- transport ----------------------------------------------------------------------------

    def _request(self, method: str, path: str, body: Optional[bytes] = None,
                 content_type: Optional[str] = None, auth: bool = False, accept: str = "application/json") -> Any:
        headers = {"Accept": accept}
        if content_type:
            headers["Content-Type"] = content_type
        if auth and self.api_key:
            headers["Authorization"] = f"Bearer {self.api_key}"
        attempt = 0
        while True:
            req = urllib.request.Request(self.base_url + path, data=body, method=method, headers=headers)
            try:
                with urllib.request.urlopen(req, timeout=self.timeout) as resp:
                    raw = resp.read()
                    if not raw:
                        return None
                    if resp.headers.get_content_type() == "application/json":
                        return json.loads(raw)
                    if resp.headers.get_content_type() == "application/x-safetensors":
                        return raw
                    return raw.decode("utf-8")
            except urllib.error.HTTPError as e:
                raw = e.read()
                try:
                    parsed = json.loads(raw) if raw else {}
                except ValueError:
                    parsed = {"error": raw.decode("utf-8", "replace"), "error_type": "unknown"}
                retry_after = e.headers.get("Retry-After")
                err = ApiError(e.code, parsed, float(retry_after) if retry_after else None)
                if e.code == 429 and attempt < self.retries:
                    attempt += 1
                    time.sleep(err.retry_after or 1.0)
                    continue
                raise err from None

    def _post(self, path: str, payload: Dict[str, Any]) -> Any:
        body = json.dumps({k: v for k, v in payload.items() if v is not None}).encode("utf-8")
        return self._request("POST", path, body, "application/json")

    # -- engine -------------------------------------------------------------------------------

    def attack(self, observations: Any, attack: str = "dapgd", policy: Optional[str] = None,
               **parameters: Any) -> Dict[str, Any]:
        """POST /v1/attack. ``parameters``: epsilon, alpha, iterations, norm, budget_space, obs_low,
        obs_high, seed, include_actions, ... (numpy scalars and arrays are fine).

        ``observations``: rows (a list of lists, or a 2-D array), or one observation (1-D). Lists
        in, the JSON answer out. A numpy array in (any float dtype), numpy out: the answer in the
        shape ``attack_array`` gives. ``adversarial_observations`` is then an array, 1-D for a
        1-D observation. ``diagnostics["per_observation"]`` is a dict of [rows] arrays, and
        ``actions`` is ``{"clean"|"adversarial": {"action"|"mean"|...: [rows, k]}}``. A numpy
        batch of ``BINARY_MIN_VALUES`` values or more goes over the binary encoding."""
        if _is_numpy(observations):
            rows, one = _numpy_rows(observations)
            if rows.size >= BINARY_MIN_VALUES:
                return _array_answer(self.attack_array(rows, attack=attack, policy=policy, **parameters), one)
            return _array_answer(self._post("/v1/attack", {"policy": policy, "observations": rows.tolist(), "attack": attack,
                                                           **_plain(parameters)}), one)
        return self._post("/v1/attack", {"policy": policy, "observations": _rows(observations, "observations"),
                                         "attack": attack, **_plain(parameters)})

    def attack_array(self, observations: Any, attack: str = "dapgd", policy: Optional[str] = None,
                     **parameters: Any) -> Dict[str, Any]:
        """POST /v1/attack in the binary encoding (numpy needed): ``observations`` a [rows, obs_dim]
        float32/float64 array; the answer's arrays come back as numpy arrays (see
        ``rlattack_client.binary.decode_response``). For large batches: no decimal text either way."""
        from . import binary

        body = binary.encode_request(observations, {"policy": policy, "attack": attack, **_plain(parameters)})
        raw = self._request("POST", "/v1/attack", body, binary.MEDIA_TYPE, accept=binary.MEDIA_TYPE)
        if not isinstance(raw, bytes):
            raise ValueError("the server did not answer in the binary encoding (an rlattack older than the safetensors wire?)")
        return binary.decode_response(raw)

    def act(self, observations: Any, policy: Optional[str] = None, mode: Optional[str] = None,
            seed: Optional[int] = None) -> Dict[str, Any]:
        """POST /v1/act: actions and distributions (mode ``deterministic`` or ``sample``).
        ``observations`` as for ``attack``; a numpy array in gives ``actions`` as a float32 array
        ([rows, k], or [k] for a 1-D observation)."""
        if not _is_numpy(observations):
            return self._post("/v1/act", {"policy": policy, "observations": _rows(observations, "observations"),
                                          "mode": mode, "seed": _plain(seed)})
        import numpy as np

        rows, one = _numpy_rows(observations)
        out = self._post("/v1/act", {"policy": policy, "observations": rows.tolist(), "mode": mode, "seed": _plain(seed)})
        actions = np.asarray(out["actions"], dtype=np.float32)
        out["actions"] = actions[0] if one else actions
        return out

    def divergence(self, p_observations: Rows, q_observations: Rows, policy: Optional[str] = None,
                   js_samples: Optional[int] = None, seed: Optional[int] = None) -> Dict[str, Any]:
        """POST /v1/divergence: divergences from π(·|p) to π(·|q), row by row."""
        return self._post("/v1/divergence", {"policy": policy, "p_observations": _rows(p_observations, "p_observations"),
                                             "q_observations": _rows(q_observations, "q_observations"),
                                             "js_samples": _plain(js_samples), "seed": _plain(seed)})

    def attacks(self) -> Dict[str, Any]:
        """GET /v1/attacks: the catalogue."""
        return self._request("GET", "/v1/attacks")

    def applicable(self, attack: str, parameters: Dict[str, Any]):
        """(kept, dropped): ``parameters`` split by whether ``attack`` takes them, as the catalogue
        says (fetched once per client). Only parameters that some attack takes are dropped, so a
        misspelt name still reaches the server and is refused there."""
        if getattr(self, "_catalogue", None) is None:
            self._catalogue = {a["name"]: {p["name"] for p in a["parameters"]} for a in self.attacks()["attacks"]}
        takes = self._catalogue.get(attack)
        if takes is None:
            return dict(parameters), {}
        known = set().union(*self._catalogue.values())
        kept = {k: v for k, v in parameters.items() if k in takes or k not in known}
        return kept, {k: v for k, v in parameters.items() if k not in kept}

    # -- policies -----------------------------------------------------------------------------

    def policies(self) -> List[Dict[str, Any]]:
        return self._request("GET", "/v1/policies")["policies"]

    def policy(self, policy_id: str) -> Dict[str, Any]:
        return self._request("GET", f"/v1/policies/{policy_id}")

    def upload_policy(self, policy_id: str, data: bytes) -> Dict[str, Any]:
        """PUT /v1/policies/{id} with a policy file's bytes (any format the engine loads)."""
        return self._request("PUT", f"/v1/policies/{policy_id}", data, "application/octet-stream", auth=True)

    def put_normalizer(self, policy_id: str, data: bytes) -> Dict[str, Any]:
        """PUT /v1/policies/{id}/normalizer with the bytes of an SB3 ``VecNormalize.save()`` file
        (``vec_normalize.pkl``): the statistics become the policy's observation normalizer, as
        ``VecNormalize`` applies them. ``data`` may also be a path to the file."""
        if isinstance(data, (str, os.PathLike)):
            with open(data, "rb") as f:
                data = f.read()
        return self._request("PUT", f"/v1/policies/{policy_id}/normalizer", data, "application/octet-stream", auth=True)

    def delete_policy(self, policy_id: str) -> None:
        self._request("DELETE", f"/v1/policies/{policy_id}", auth=True)

    # -- learned adversaries ------------------------------------------------------------------

    def adversaries(self) -> List[Dict[str, Any]]:
        """GET /v1/adversaries: each with its spec under ``adversary`` (kind, objective, epsilon,
        budget_space, victim_sha256)."""
        return self._request("GET", "/v1/adversaries")["policies"]

    def adversary(self, adversary_id: str) -> Dict[str, Any]:
        return self._request("GET", f"/v1/adversaries/{adversary_id}")

    def upload_adversary(self, adversary_id: str, data: Any, spec: Optional[Dict[str, Any]] = None) -> Dict[str, Any]:
        """PUT /v1/adversaries/{id} with an adversary file's bytes (or a path to it). ``spec``: what
        the adversary is, for a file that cannot say it itself (an SB3 ``model.save()`` zip):
        ``adversary`` (sa-rl, pa-ad), ``objective`` (reward, cost), ``epsilon``, ``budget_space``,
        ``victim_sha256``; ``AdversaryEnv.spec()`` gives it for the env the adversary trained in."""
        if isinstance(data, (str, os.PathLike)):
            with open(data, "rb") as f:
                data = f.read()
        query = ("?" + urllib.parse.urlencode({k: str(v) for k, v in spec.items()})) if spec else ""
        return self._request("PUT", f"/v1/adversaries/{adversary_id}{query}", data, "application/octet-stream", auth=True)

    def delete_adversary(self, adversary_id: str) -> None:
        self._request("DELETE", f"/v1/adversaries/{adversary_id}", auth=True)

    # -- service ------------------------------------------------------------------------------

    def health(self) -> Dict[str, Any]:
        return self._request("GET", "/health")

    def ready(self) -> Dict[str, Any]:
        return self._request("GET", "/ready")

    def info(self) -> Dict[str, Any]:
        return self._request("GET", "/info")

    def metrics(self) -> str:
        return self._request("GET", "/metrics")

    def openapi(self) -> Dict[str, Any]:
        return self._request("GET", "/openapi.json")

    def wait_ready(self, timeout: float = 30.0) -> None:
        """Polls /health until it answers 200 or ``timeout`` seconds pass."""
        deadline = time.monotonic() + timeout
        while True:
            try:
                self.health()
                return
            except (OSError, ApiError):
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.1)
