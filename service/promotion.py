"""When a scheduled re-training replaces the active policy: a paired comparison that noise cannot fake.

The pipeline verifies the candidate and the incumbent on the same seeded starts (episode i of both
starts from the same state). Single readings near the top carry 3-8 % noise against a success band
~5 % wide, so "better or equal on one verification's success rate and mean length" would promote a
policy over an identical one whenever noise favours it, which on a tie in success is about half the
time (tests/service/test_retrain.py measures it). The comparison is paired, per episode:

- **confirmed success** (the machine's success rule, what a real machine can see): an exact
  one-sided McNemar test on the discordant pairs (candidate succeeded where the incumbent did not,
  and the reverse): p = P(X >= b | X ~ Binomial(b + c, 1/2));
- **machine time** (writes + readings per episode): a one-sided Wilcoxon signed-rank test that the
  candidate's is smaller (pairs with equal time drop out; SciPy's exact distribution for small n),
  counted only when the candidate does not lose more successes than it wins (b >= c).

The candidate is better when either test is significant at `alpha / 2` (Bonferroni over the two:
the chance that an identical policy is promoted by noise is at most `alpha`, default 0.05). With
the pipeline's 20 episodes a success difference needs 6 discordant pairs all one way (p = 0.016),
a time difference a consistent shortening. The decision and every statistic go into the training
run's `metrics["promotion"]["comparison"]`.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.stats import binomtest, wilcoxon

from service.runs.requests import DEFAULT_PROMOTION_ALPHA


def paired_comparison(candidate: dict[str, list[Any]] | None, incumbent: dict[str, list[Any]] | None,
                      alpha: float = DEFAULT_PROMOTION_ALPHA) -> dict[str, Any]:
    """Is the candidate better than the incumbent on the same starts? Inputs are verification runs'
    `per_episode` (service.runs.verification): `confirmed` and `machine_time` lists in start order; a
    verification without them pairs nothing, and nothing unpaired is shown better."""
    if candidate is None or incumbent is None:
        return {"rule": "paired", "alpha": alpha, "pairs": 0, "better": False,
                "why": "no per-episode outcomes to pair"}
    n = min(len(candidate["confirmed"]), len(incumbent["confirmed"]))
    if n == 0:
        return {"rule": "paired", "alpha": alpha, "pairs": 0, "better": False, "why": "no paired episodes"}
    new_ok = np.asarray(candidate["confirmed"][:n], dtype=bool)
    old_ok = np.asarray(incumbent["confirmed"][:n], dtype=bool)
    wins, losses = int(np.sum(new_ok & ~old_ok)), int(np.sum(old_ok & ~new_ok))
    p_success = float(binomtest(wins, wins + losses, 0.5, alternative="greater").pvalue) if wins + losses else 1.0
    new_time = np.asarray(candidate["machine_time"][:n], dtype=np.float64)
    old_time = np.asarray(incumbent["machine_time"][:n], dtype=np.float64)
    differences = new_time - old_time
    nonzero = differences[differences != 0]
    # exact for untied differences; with ties the normal approximation (SciPy's exact one assumes none)
    exact = len(nonzero) <= 50 and len(np.unique(np.abs(nonzero))) == len(nonzero)
    p_time = float(wilcoxon(nonzero, alternative="less", method="exact" if exact else "approx").pvalue) \
        if len(nonzero) else 1.0
    each = alpha / 2
    by_success = p_success < each
    by_time = wins >= losses and p_time < each
    if by_success:
        why = f"more confirmed successes on the same starts ({wins} won, {losses} lost; p = {p_success:.3g})"
    elif by_time:
        why = f"less machine time on the same starts (median difference {float(np.median(differences)):+g}; " \
              f"p = {p_time:.3g}) without losing successes ({wins} won, {losses} lost)"
    else:
        why = f"not shown better at alpha {alpha:g}: successes p = {p_success:.3g} ({wins} won, {losses} lost), " \
              f"machine time p = {p_time:.3g}"
    return {
        "rule": "paired", "alpha": alpha, "alpha_per_test": each, "pairs": n,
        "confirmed": {"candidate": int(new_ok.sum()), "incumbent": int(old_ok.sum()), "candidate_only": wins,
                      "incumbent_only": losses, "test": "exact one-sided McNemar", "p": p_success},
        "machine_time": {"candidate_median": float(np.median(new_time)), "incumbent_median": float(np.median(old_time)),
                         "median_difference": float(np.median(differences)), "nonzero_pairs": len(nonzero),
                         "test": "one-sided Wilcoxon signed-rank", "p": p_time},
        "better": bool(by_success or by_time), "why": why,
    }
