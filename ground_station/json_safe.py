"""JSON-safe values for the API, the store and the exports (NaN and numpy have no JSON)."""
from __future__ import annotations

import math

import numpy as np


def finite_or_none(v):
    return v if isinstance(v, (int, float)) and math.isfinite(v) else None


def plain(obj):
    """JSON-safe copy: numpy scalars/arrays to Python, NaN/inf to None."""
    if isinstance(obj, dict):
        return {str(k): plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [plain(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return plain(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        f = float(obj)
        return f if math.isfinite(f) else None
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, bytes):
        return None
    return obj
