"""The statistics of the reports, computed by scipy: the Wilson score interval of a success
rate and the exact sign test of two policies run on the same seeds
(``scipy.stats.binomtest``)."""

from __future__ import annotations

from scipy.stats import binomtest


def wilson_interval(successes: int, trials: int) -> tuple[float, float]:
    """95 % Wilson score interval of a binomial proportion, as (low, high) in [0, 1]
    (``binomtest(...).proportion_ci(method="wilson")``). No trials: (0, 1)."""
    if trials < 0 or not 0 <= successes <= max(trials, 0):
        raise ValueError(f"need 0 <= successes <= trials, got {successes} / {trials}")
    if trials == 0:
        return 0.0, 1.0
    ci = binomtest(int(successes), int(trials)).proportion_ci(0.95, method="wilson")
    # at p = 0 or 1 one bound is exactly 0 or 1; rounding would put it a hair inside (an error
    # bar from the rate to that bound would then be negative)
    lo = 0.0 if successes == 0 else max(0.0, float(ci.low))
    hi = 1.0 if successes == trials else min(1.0, float(ci.high))
    return lo, hi


def sign_test(a_only: int, b_only: int) -> float:
    """Two-sided exact sign test (McNemar's exact test) of paired trials: ``a_only`` trials
    that policy A won and B lost on the same task and seed, ``b_only`` the reverse (the
    concordant pairs carry no information). Under "neither is better" the discordant pairs
    split as Binomial(n, 1/2): the two-sided ``binomtest`` p-value (twice the smaller tail, at
    most 1)."""
    if a_only < 0 or b_only < 0:
        raise ValueError(f"discordant counts must be >= 0, got {a_only}, {b_only}")
    n = a_only + b_only
    if n == 0:
        return 1.0
    return float(binomtest(int(min(a_only, b_only)), n, 0.5).pvalue)


def paired_outcomes(rows_a: list[dict], rows_b: list[dict]) -> dict:
    """The sign test of two policies' trial rows (each with ``task``, ``seed``, ``success``)
    over the (task, seed) pairs both ran: {"pairs", "a_only", "b_only", "p"}."""
    a = {(r["task"], r["seed"]): bool(r["success"]) for r in rows_a}
    b = {(r["task"], r["seed"]): bool(r["success"]) for r in rows_b}
    common = a.keys() & b.keys()
    a_only = sum(a[k] and not b[k] for k in common)
    b_only = sum(b[k] and not a[k] for k in common)
    return {
        "pairs": len(common),
        "a_only": a_only,
        "b_only": b_only,
        "p": sign_test(a_only, b_only),
    }
