"""Paired statistics for agents that played the same games: a cluster bootstrap and McNemar.

Cluster bootstrap: the games fall into clusters (source images, or areas); a resample draws as
many clusters as there are, with replacement, and takes each drawn cluster's games whole. A
statistic is a ratio of sums over the drawn clusters (e.g. successes / games), so a cluster
counts by its size, exactly as in the point estimate. The interval is the percentile interval
of the resampled statistic. Every statistic of one report uses the same resamples (the same
seeded weights), so differences between agents are paired.

McNemar's exact test: of the games exactly one of two agents solved (b: only A, c: only B),
is b ~ Binomial(b + c, 1/2)? Two-sided p from `scipy.stats.binomtest`; p = 1 without
discordant games. (`app/services/statistics.py` runs the same test on humans against agents.)
"""

from __future__ import annotations

import numpy as np
from scipy.stats import binomtest


class ClusterBootstrap:
    """Seeded resampling weights over clusters: `weights[b, c]` is how often resample b drew cluster c."""

    def __init__(self, clusters: list[str], resamples: int = 2000, seed: int = 0, confidence: float = 0.95):
        self.names = sorted(set(clusters))
        self.index = {c: i for i, c in enumerate(self.names)}
        self.of_game = np.array([self.index[c] for c in clusters], dtype=np.int64)
        self.resamples, self.seed, self.confidence = int(resamples), int(seed), float(confidence)
        C = len(self.names)
        rng = np.random.default_rng(seed)
        self.weights = rng.multinomial(C, np.full(C, 1.0 / C), size=self.resamples).astype(np.float64) if C else \
            np.zeros((self.resamples, 0))

    @property
    def n_clusters(self) -> int:
        return len(self.names)

    def sums(self, values) -> np.ndarray:
        """Per-cluster sums of per-game values (NaN values count as 0)."""
        v = np.nan_to_num(np.asarray(values, dtype=np.float64))
        return np.bincount(self.of_game, weights=v, minlength=self.n_clusters)

    def ratio_ci(self, numerator, denominator) -> tuple[float, float] | None:
        """Percentile interval of sum(numerator) / sum(denominator) over resampled clusters
        (per-game values; resamples whose denominator is 0 are dropped). None with < 2 clusters."""
        if self.n_clusters < 2 or self.resamples < 1:
            return None
        num, den = self.sums(numerator), self.sums(denominator)
        top, bottom = self.weights @ num, self.weights @ den
        ok = bottom > 0
        if not ok.any():
            return None
        stat = top[ok] / bottom[ok]
        a = (1 - self.confidence) / 2
        lo, hi = np.quantile(stat, [a, 1 - a])
        return float(lo), float(hi)

    def mean_ci(self, values, scale: float = 1.0) -> tuple[float, float] | None:
        """Interval of the mean of per-game values (NaN = the game does not count), times `scale`."""
        v = np.asarray(values, dtype=np.float64)
        ci = self.ratio_ci(np.where(np.isnan(v), 0.0, v), (~np.isnan(v)).astype(np.float64))
        return None if ci is None else (scale * ci[0], scale * ci[1])

    def describe(self, what: str) -> dict:
        return {"clusters": what, "n_clusters": self.n_clusters, "resamples": self.resamples, "seed": self.seed,
                "confidence": self.confidence, "method": "percentile, clusters resampled with replacement"}


def mcnemar(a, b) -> dict:
    """McNemar's exact test on paired binary outcomes of agents A and B (same games, same order)."""
    a, b = np.asarray(a, bool), np.asarray(b, bool)
    if a.shape != b.shape:
        raise ValueError(f"paired outcomes differ in length: {a.shape} and {b.shape}")
    a_only, b_only = int(np.sum(a & ~b)), int(np.sum(~a & b))
    p = float(binomtest(a_only, a_only + b_only, 0.5).pvalue) if a_only + b_only else (1.0 if a.size else None)
    return {"pairs": int(a.size), "both": int(np.sum(a & b)), "a_only": a_only, "b_only": b_only,
            "neither": int(np.sum(~a & ~b)), "p_value": p}
