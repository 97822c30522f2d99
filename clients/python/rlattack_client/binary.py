"""The binary encoding of ``/v1/attack``: a safetensors file each way, written and read with numpy
alone (no ``safetensors`` package needed).

A safetensors file is an 8-byte little-endian header length, a JSON header
``{"name": {"dtype", "shape", "data_offsets": [begin, end]}, "__metadata__": {str: str}}`` and
the raw little-endian tensor bytes (https://github.com/huggingface/safetensors, "Format").

Request: the tensor ``observations`` [rows, obs_dim] (float32 or float64) and
``__metadata__["request"]`` = the JSON of every other field. Answer: ``adversarial_observations``
[rows, obs_dim] float32, ``diagnostics.<name>`` [rows] float64, ``diagnostics.nan_gradients``
[rows] uint32, with ``include_actions`` ``actions.<clean|adversarial>.<part>`` [rows, k] float32,
and ``__metadata__["response"]`` = the rest of the JSON answer.
"""

from __future__ import annotations

import json
import struct
from typing import Any, Dict, Tuple

import numpy as np

MEDIA_TYPE = "application/x-safetensors"

_DTYPES = {"F32": np.dtype("<f4"), "F64": np.dtype("<f8"), "U32": np.dtype("<u4"), "I32": np.dtype("<i4"),
           "I64": np.dtype("<i8"), "U8": np.dtype("u1"), "F16": np.dtype("<f2")}
_NAMES = {v: k for k, v in _DTYPES.items()}


def encode(tensors: Dict[str, np.ndarray], metadata: Dict[str, str]) -> bytes:
    """A safetensors file of ``tensors`` (C order, little-endian) with string ``metadata``."""
    header: Dict[str, Any] = {"__metadata__": metadata}
    blobs, offset = [], 0
    for name in sorted(tensors):
        a = np.ascontiguousarray(tensors[name])
        dt = a.dtype.newbyteorder("<") if a.dtype.byteorder == ">" else a.dtype
        if dt not in _NAMES:
            raise ValueError(f"tensor {name!r}: dtype {a.dtype} has no safetensors name here")
        raw = a.astype(dt, copy=False).tobytes()
        header[name] = {"dtype": _NAMES[dt], "shape": list(a.shape), "data_offsets": [offset, offset + len(raw)]}
        blobs.append(raw)
        offset += len(raw)
    head = json.dumps(header, separators=(",", ":")).encode("utf-8")
    head += b" " * (-len(head) % 8)  # the format pads the header to 8 bytes
    return struct.pack("<Q", len(head)) + head + b"".join(blobs)


def decode(data: bytes) -> Tuple[Dict[str, np.ndarray], Dict[str, str]]:
    """The tensors (read-only views into ``data``) and the metadata of a safetensors file."""
    if len(data) < 8:
        raise ValueError("not a safetensors file: shorter than its 8-byte header length")
    (n,) = struct.unpack("<Q", data[:8])
    if 8 + n > len(data):
        raise ValueError("not a safetensors file: the header runs past the end")
    header = json.loads(data[8:8 + n].decode("utf-8"))
    metadata = header.pop("__metadata__", None) or {}
    body = memoryview(data)[8 + n:]
    out = {}
    for name, info in header.items():
        begin, end = info["data_offsets"]
        dt = _DTYPES[info["dtype"]]
        a = np.frombuffer(body[begin:end], dtype=dt)
        out[name] = a.reshape(info["shape"])
    return out, metadata


def encode_request(observations: np.ndarray, parameters: Dict[str, Any]) -> bytes:
    obs = np.asarray(observations)
    if obs.ndim != 2:
        raise ValueError(f"observations must be 2-D [rows, obs_dim], got shape {obs.shape}")
    if obs.dtype not in (np.float32, np.float64):
        obs = obs.astype(np.float64)
    params = {k: v for k, v in parameters.items() if v is not None}
    return encode({"observations": obs}, {"request": json.dumps(params)})


def decode_response(data: bytes) -> Dict[str, Any]:
    """The answer as the JSON one is shaped, its arrays as numpy arrays:
    ``adversarial_observations`` [rows, obs_dim]; ``diagnostics["per_observation"]`` a dict of
    [rows] arrays (``bhattacharyya``, ``kl``, ..., ``nan_gradients``); ``actions`` (with
    ``include_actions``) ``{"clean"|"adversarial": {"action"|"mean"|"std"|"probabilities": [rows, k]}}``."""
    tensors, metadata = decode(data)
    resp = json.loads(metadata["response"])
    resp["adversarial_observations"] = tensors.pop("adversarial_observations")
    per: Dict[str, np.ndarray] = {}
    actions: Dict[str, Dict[str, np.ndarray]] = {}
    for name, a in tensors.items():
        parts = name.split(".")
        if parts[0] == "diagnostics" and len(parts) == 2:
            per[parts[1]] = a
        elif parts[0] == "actions" and len(parts) == 3:
            actions.setdefault(parts[1], {})[parts[2]] = a
    resp["diagnostics"]["per_observation"] = per
    if actions:
        resp["actions"] = actions
    return resp
