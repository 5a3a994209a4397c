r"""Uncertainty for the studies: cluster-bootstrap intervals and equivalence tests.

The points of a study are not independent: the points of one weight seed share its initial
weights (and the NN points of one seed share one NN curve). Intervals therefore resample
**clusters** (the seeds), not points: a bootstrap replicate draws as many seeds as there are,
with replacement, and takes the statistic of all their points together. Percentile intervals,
``n_boot`` replicates from a fixed seed, so a study's tables are reproducible to the digit.

Equivalence is tested as two one-sided tests (TOST) at level 5%: a ratio is **equivalent** to 1
within a margin ``m`` when its 90% interval lies inside ``[1 - m, 1 + m]``; **different** when
its 90% interval excludes 1 and is not inside the margin; otherwise **inconclusive**.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

__all__ = ["Interval", "cluster_bootstrap", "equivalence", "fmt_interval"]


@dataclass(frozen=True)
class Interval:
    """A statistic with its percentile interval: ``estimate [low, high]`` at ``level``, from ``n``
    values in ``clusters`` clusters."""

    estimate: float
    low: float
    high: float
    level: float
    n: int
    clusters: int


def cluster_bootstrap(
    values: Sequence[float],
    clusters: Sequence,
    statistic: Callable[[np.ndarray], float] = np.median,
    *,
    level: float = 0.95,
    n_boot: int = 2000,
    seed: int = 0,
) -> Interval | None:
    """The ``statistic`` of ``values`` with a cluster-bootstrap percentile interval (module docstring).

    Parameters
    ----------
    values: ``(n,)`` finite numbers; clusters: ``(n,)`` the cluster of each value (any hashable);
    statistic: of a 1-D array; level: of the interval, in (0, 1); n_boot: replicates; seed: of the
    replicates' draws.

    Returns ``None`` when there are no values. One cluster gives the interval of the point estimate
    (no spread can be estimated): ``low = high = estimate``.
    """
    v = np.asarray(values, dtype=float)
    if v.ndim != 1 or len(v) != len(clusters):
        raise ValueError(
            f"values, clusters: expected two 1-D sequences of one length, got {v.shape}, {len(clusters)}"
        )
    if not 0 < level < 1:
        raise ValueError(f"level: expected a value in (0, 1), got {level!r}")
    if not np.isfinite(v).all():
        raise ValueError("values: expected finite numbers (leave out the points without a value)")
    if len(v) == 0:
        return None
    ids = {c: i for i, c in enumerate(dict.fromkeys(clusters))}
    members = [[] for _ in ids]
    for j, c in enumerate(clusters):
        members[ids[c]].append(j)
    est = float(statistic(v))
    k = len(members)
    if k == 1:
        return Interval(est, est, est, level, len(v), 1)
    rng = np.random.default_rng(seed)
    draws = rng.integers(0, k, size=(n_boot, k))
    reps = np.empty(n_boot)
    parts = [v[m] for m in members]
    for b in range(n_boot):
        reps[b] = statistic(np.concatenate([parts[i] for i in draws[b]]))
    lo, hi = np.quantile(reps, [(1 - level) / 2, (1 + level) / 2])
    return Interval(est, float(lo), float(hi), level, len(v), k)


def equivalence(ci90: Interval | None, margin: float) -> str:
    """``"equivalent"``, ``"different"`` or ``"inconclusive"``: the TOST verdict on a ratio whose
    90% interval is ``ci90``, with the margin ``margin`` (0.05: within +-5% of 1)."""
    if ci90 is None:
        return "no data"
    if 1 - margin <= ci90.low and ci90.high <= 1 + margin:
        return "equivalent"
    if ci90.low > 1 or ci90.high < 1:
        return "different"
    return "inconclusive"


def fmt_interval(ci: Interval | None, fmt: str = ".3f") -> str:
    """``estimate [low, high]`` (an en dash without data)."""
    if ci is None:
        return "–"
    return f"{ci.estimate:{fmt}} [{ci.low:{fmt}}, {ci.high:{fmt}}]"
