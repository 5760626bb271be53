"""Confidence intervals of success rates, and the paired test of two policies played on the same seeds."""

from __future__ import annotations

import math


def wilson(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """The 95% Wilson score interval of a success rate (sound at 0 and 1, unlike the normal approximation)."""
    if n == 0:
        return (float("nan"), float("nan"))
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return (max(0.0, centre - half), min(1.0, centre + half))


def newcombe(k1: int, n1: int, k2: int, n2: int, z: float = 1.96) -> tuple[float, float, float]:
    """The difference of two success rates ``k1/n1 - k2/n2`` and its 95% interval (Newcombe's hybrid score
    interval, method 10, built from the two Wilson intervals): ``(difference, low, high)``."""
    if n1 == 0 or n2 == 0:
        return (float("nan"), float("nan"), float("nan"))
    p1, p2 = k1 / n1, k2 / n2
    (l1, u1), (l2, u2) = wilson(k1, n1, z), wilson(k2, n2, z)
    d = p1 - p2
    return (d, d - math.sqrt((p1 - l1) ** 2 + (u2 - p2) ** 2), d + math.sqrt((u1 - p1) ** 2 + (p2 - l2) ** 2))


def mcnemar(only_a: int, only_b: int) -> float:
    """The exact two-sided McNemar p-value of paired outcomes: ``only_a`` seeds won by one side alone, ``only_b``
    by the other (a binomial test of the discordant pairs at 1/2). Two policies played on the same seeds are
    compared by it more sharply than by their two intervals, which ignore that the seeds are shared."""
    n = only_a + only_b
    if n == 0:
        return 1.0
    return min(1.0, 2 * sum(math.comb(n, i) for i in range(min(only_a, only_b) + 1)) / 2**n)
