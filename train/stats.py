"""Means with confidence intervals over episodes (Student's t)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from scipy import stats


def _finite(values: Sequence[float], level: float) -> np.ndarray:
    """The finite values (NaN, e.g. a formation never reached, is dropped); ``level`` checked."""
    if not 0 < level < 1:
        raise ValueError(f"level: expected a probability in (0, 1), got {level!r}")
    x = np.asarray(values, dtype=float)
    return x[np.isfinite(x)]


def mean_ci(values: Sequence[float], level: float = 0.95) -> tuple[float, float, float]:
    """``(mean, low, high)``: the two-sided Student-t interval for the mean.

    NaN values (e.g. a formation never reached) are dropped; with fewer than two finite values
    the interval is the mean itself (one value) or NaN (none).
    """
    x = _finite(values, level)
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


#: Resamples of ``iqm_ci``'s bootstrap (changing the seed moved its bounds by about 1% of the
#: interval's width on 10 normal samples); fixed, with the seed, so results.csv is a function
#: of the episodes alone.
BOOTSTRAP_RESAMPLES = 2000


def iqm_ci(
    values: Sequence[float],
    level: float = 0.95,
    resamples: int = BOOTSTRAP_RESAMPLES,
    seed: int = 0,
) -> tuple[float, float, float]:
    """``(IQM, low, high)``: the interquartile mean (the 25%-trimmed mean, rliable's
    ``aggregate_iqm``, the RL reporting standard of Agarwal et al. 2021) and its percentile
    bootstrap interval over episodes (rliable's stratified bootstrap with one task).

    Robust where the mean is not: one episode that loses its leader for good moves the mean of
    ten a lot and the IQM little. NaN values are dropped; fewer than two finite values give the
    value itself (one) or NaN (none). Deterministic for a given ``seed``.
    """
    x = _finite(values, level)
    if x.size == 0:
        return math.nan, math.nan, math.nan
    m = float(stats.trim_mean(x, 0.25))
    if x.size == 1 or np.all(x == x[0]):
        return m, m, m
    res = stats.bootstrap(
        (x,),
        lambda s, axis: stats.trim_mean(s, 0.25, axis=axis),
        confidence_level=level,
        n_resamples=resamples,
        method="percentile",
        random_state=np.random.default_rng(seed),  # `rng=` only from scipy 1.15
    )
    lo, hi = float(res.confidence_interval.low), float(res.confidence_interval.high)
    return m, min(lo, m), max(hi, m)
