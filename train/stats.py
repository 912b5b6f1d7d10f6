"""Means with confidence intervals over episodes (Student's t)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from scipy import stats


def mean_ci(values: Sequence[float], level: float = 0.95) -> tuple[float, float, float]:
    """``(mean, low, high)``: the two-sided Student-t interval for the mean.

    NaN values (e.g. a formation never reached) are dropped; with fewer than two finite values
    the interval is the mean itself (one value) or NaN (none).
    """
    if not 0 < level < 1:
        raise ValueError(f"level: expected a probability in (0, 1), got {level!r}")
    x = np.asarray(values, dtype=float)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return math.nan, math.nan, math.nan
    m = float(x.mean())
    if x.size == 1:
        return m, m, m
    half = float(stats.t.ppf(0.5 + level / 2, df=x.size - 1) * x.std(ddof=1) / math.sqrt(x.size))
    return m, m - half, m + half


def aggregate(metrics: Sequence[dict], level: float = 0.95) -> dict[str, dict[str, float]]:
    """Per metric: mean, CI bounds and the number of finite values, over episodes."""
    keys = [
        k for k, v in metrics[0].items() if isinstance(v, (int, float)) and not isinstance(v, bool)
    ]
    out = {}
    for k in keys:
        vals = [float(m[k]) for m in metrics]
        mean, lo, hi = mean_ci(vals, level)
        out[k] = {"mean": mean, "ci_low": lo, "ci_high": hi, "n": int(np.isfinite(vals).sum())}
    return out
