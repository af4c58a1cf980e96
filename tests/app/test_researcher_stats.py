"""The comparison's statistics on hand-made numbers: McNemar's exact test, the bootstrap that
resamples participants, and the report's tables."""

from __future__ import annotations

import math

import pytest

from app.services import statistics as stats


def exact_p(b: int, c: int) -> float:
    n = b + c
    return min(1.0, 2 * sum(math.comb(n, i) for i in range(min(b, c) + 1)) / 2 ** n) if n else 1.0


@pytest.mark.parametrize("human, agent, cells", [
    ([1, 1, 0, 0, 1], [0, 1, 1, 0, 0], (1, 2, 1, 1)),
    ([1] * 8 + [0] + [1, 0], [0] * 8 + [1] + [1, 0], (1, 8, 1, 1)),
    ([1, 0, 1], [1, 0, 1], (2, 0, 0, 1)),
    ([0] * 12, [1] * 12, (0, 0, 12, 0)),
])
def test_mcnemar_exact(human, agent, cells):
    t = stats.mcnemar([bool(x) for x in human], [bool(x) for x in agent])
    assert (t["both"], t["human_only"], t["agent_only"], t["neither"]) == cells
    assert t["pairs"] == len(human)
    assert t["p_value"] == pytest.approx(exact_p(cells[1], cells[2]), rel=1e-12)


def test_mcnemar_without_pairs():
    assert stats.mcnemar([], [])["p_value"] is None


def test_mcnemar_known_value():
    # 8 discordant pairs for the humans, 1 for the agent: p = 2 * (1 + 9) / 2^9
    t = stats.mcnemar([True] * 8 + [False], [False] * 8 + [True])
    assert t["p_value"] == pytest.approx(20 / 512)


def test_bootstrap_resamples_participants_whole():
    # A solved all 10 of their games, B none: a resample is AA, AB or BB, so 100, 50 or 0 %.
    groups = ["A"] * 10 + ["B"] * 10
    values = [1.0] * 10 + [0.0] * 10
    assert stats.cluster_bootstrap(groups, values, 2000, seed=0) == (0.0, 100.0)
    # resampling games one by one would have given a narrow interval around 50 %
    assert stats.cluster_bootstrap(list(range(20)), values, 2000, seed=0)[0] > 20


def test_bootstrap_is_seeded_and_bounded():
    groups = [f"p{i // 4}" for i in range(24)]
    values = [float((i * 7) % 3 == 0) for i in range(24)]
    rates = [100 * sum(values[i:i + 4]) / 4 for i in range(0, 24, 4)]
    a = stats.cluster_bootstrap(groups, values, 1000, seed=5)
    assert a == stats.cluster_bootstrap(groups, values, 1000, seed=5)
    point = 100 * sum(values) / len(values)
    assert min(rates) <= a[0] <= point <= a[1] <= max(rates)
    # a difference against a baseline: every participant's agent is 25 points better -> exactly +25
    base = [0.0] * 24
    better = [1.0 if i % 4 == 0 else 0.0 for i in range(24)]
    assert stats.cluster_bootstrap(groups, better, 500, seed=0, baseline=base) == pytest.approx((25.0, 25.0))
    assert stats.cluster_bootstrap(["only"] * 5, [1.0] * 5, 500, seed=0) is None       # one participant: none
    assert stats.cluster_bootstrap(groups, values, 0, seed=0) is None


def test_tables_format_what_the_report_holds():
    assert stats._ci((-45.0, 25.0)) == "-45.0 to 25.0" and stats._ci((4.6, 69.9)) == "4.6–69.9"
    assert stats._ci(None) == "–" and stats._p(0.00012) == "1.2e-04" and stats._p(0.5) == "0.500"
