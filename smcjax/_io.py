"""Small file helpers shared by the studies and the command line (atomic writes)."""

from __future__ import annotations

import json
import math
import os


def write_json(path: str, obj) -> None:
    """Write JSON atomically (tmp file + rename); NaN/inf become null."""
    def clean(x):
        if isinstance(x, float) and not math.isfinite(x):
            return None
        if isinstance(x, dict):
            return {k: clean(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [clean(v) for v in x]
        return x

    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    tmp = f"{path}.tmp"
    with open(tmp, "w") as f:
        json.dump(clean(obj), f, indent=2)
    os.replace(tmp, path)


__all__ = ["write_json"]
