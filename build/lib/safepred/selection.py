"""The selection rule that decides the champion and ranks a sweep's variants, on the
selection split (cal) only: the highest mean F1 over horizons among the models whose mean
FPR keeps within ``max_fpr``."""

from __future__ import annotations

#: The selection rule's default bound on the mean cal FPR (unsafe windows called safe at
#: P(safe) > 0.5), for the champion and the sweep alike. Without it F1 alone decides, and
#: F1 of the safe class rewards calling everything safe where most windows are safe: the
#: CartPole sweep's F1 leader let 80 % of unsafe cal windows pass.
MAX_FPR = 0.1


def selection_score(metrics: dict[str, float], max_fpr: float | None = None
                    ) -> tuple[float, float] | None:
    """The selection rule on the selection split (``cal/*`` metrics only): (mean F1, mean
    FPR) over the horizons, or None when the run has none. The FPR is nan when no horizon
    has one (no unsafe window in cal): unknown, not zero. A model is better when its FPR
    keeps within ``max_fpr`` (if given) and its F1 is higher."""
    f1 = [v for k, v in metrics.items() if k.startswith("cal/f1_k")]
    fpr = [v for k, v in metrics.items() if k.startswith("cal/fpr_k") and v == v]
    if not f1:
        return None
    return float(sum(f1) / len(f1)), float(sum(fpr) / len(fpr)) if fpr else float("nan")


def beats(new: tuple[float, float], old: tuple[float, float], max_fpr: float | None) -> bool:
    """Whether selection score ``new`` beats ``old`` under the rule of ``selection_score``:
    with ``max_fpr``, a model within the bound beats one that is not (an unknown FPR is
    not shown to be within it); of two outside it the lower FPR wins; otherwise, and
    where the FPRs cannot tell, the higher F1. First of all, a model that calls no safe
    window safe (F1 0: an alarm that never stops, FPR 0 by construction) loses to any
    that does: it meets every FPR bound and predicts nothing."""
    new_some, old_some = bool(new[0] > 0), bool(old[0] > 0)  # nan: False
    if new_some != old_some:
        return new_some
    if max_fpr is not None:
        new_in, old_in = bool(new[1] <= max_fpr), bool(old[1] <= max_fpr)  # nan: False
        if new_in != old_in:
            return new_in
        if not new_in and new[1] == new[1] and old[1] == old[1] and new[1] != old[1]:
            return new[1] < old[1]
    return new[0] > old[0]
