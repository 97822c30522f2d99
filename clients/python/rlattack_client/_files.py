"""Small file helpers the evaluator, the report and the merge share."""

from __future__ import annotations

import json
import os
from typing import Any


def write_atomic(path: str, value: Any) -> None:
    """JSON written to a temporary file, then renamed: a reader never sees half a file."""
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(value, f, indent=1)
    os.replace(tmp, path)
