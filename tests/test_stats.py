"""Cluster-bootstrap intervals and the equivalence verdicts (mann_torch.outputs.stats)."""

import numpy as np
import pytest

from mann_torch.outputs.stats import Interval, cluster_bootstrap, equivalence, fmt_interval


def test_intervals_cover_the_true_mean_at_about_their_level():
    """200 seeded data sets of 10 clusters x 5 values, a cluster effect of std 1 and noise of std 0.5:
    the 90% interval of the mean covers the true mean 0 in about 90% of them (the bootstrap's
    percentile interval runs a little narrow at 10 clusters)."""
    rng = np.random.default_rng(1)
    hits = 0
    for _ in range(200):
        effects = rng.normal(0, 1, 10)
        values = np.repeat(effects, 5) + rng.normal(0, 0.5, 50)
        ci = cluster_bootstrap(values, np.repeat(np.arange(10), 5), np.mean, level=0.9, n_boot=400)
        hits += ci.low <= 0.0 <= ci.high
    assert 0.78 <= hits / 200 <= 0.97


def test_clusters_widen_the_interval_over_independent_points():
    rng = np.random.default_rng(2)
    values = np.repeat(rng.normal(0, 1, 8), 25) + rng.normal(0, 0.1, 200)
    by_cluster = cluster_bootstrap(values, np.repeat(np.arange(8), 25), np.mean)
    as_points = cluster_bootstrap(values, np.arange(200), np.mean)
    assert (by_cluster.high - by_cluster.low) > 3 * (as_points.high - as_points.low)
    assert (by_cluster.n, by_cluster.clusters) == (200, 8)


def test_reproducible_and_degenerate_cases():
    v, c = [1.0, 2.0, 3.0, 4.0], ["a", "a", "b", "b"]
    assert cluster_bootstrap(v, c) == cluster_bootstrap(v, c)  # a fixed seed
    one = cluster_bootstrap(v, ["a"] * 4)
    assert (one.estimate, one.low, one.high) == (2.5, 2.5, 2.5)
    assert cluster_bootstrap([], []) is None
    with pytest.raises(ValueError, match="finite"):
        cluster_bootstrap([1.0, float("nan")], [0, 1])
    with pytest.raises(ValueError, match="one length"):
        cluster_bootstrap([1.0], [0, 1])


@pytest.mark.parametrize(
    ("low", "high", "verdict"),
    [
        (0.97, 1.04, "equivalent"),
        (0.94, 1.01, "inconclusive"),
        (1.02, 1.08, "different"),
        (1.01, 1.03, "equivalent"),  # inside the margin although it excludes 1: equivalent wins
        (0.80, 0.90, "different"),
    ],
)
def test_equivalence_verdicts(low, high, verdict):
    assert equivalence(Interval(1.0, low, high, 0.9, 10, 5), 0.05) == verdict


def test_format():
    assert fmt_interval(Interval(1.0, 0.9, 1.1, 0.95, 3, 3)) == "1.000 [0.900, 1.100]"
    assert fmt_interval(None) == "–" and equivalence(None, 0.05) == "no data"
