"""The train / held-out split of a store's scenario ids, shared by the trainers and the benchmark."""

from __future__ import annotations

from collections.abc import Sequence


def holdout_count(n: int, holdout_fraction: float) -> int:
    """How many of n scenes a split holds out: the rounded fraction, at least one when the fraction is above 0
    and there are two scenes or more; raises when none would be left to train on."""
    n_hold = int(round(n * holdout_fraction))
    if holdout_fraction > 0 and n_hold == 0 and n > 1:
        n_hold = 1
    if n_hold >= n and n_hold > 0:
        raise ValueError(f"holdout_fraction {holdout_fraction} leaves no training scenario out of {n}")
    return n_hold


def split_ids(ids: Sequence[str], holdout_fraction: float) -> tuple[list[str], list[str]]:
    """(train ids, held-out ids): the last `holdout_fraction` of the store's order is held out (at least one
    when the fraction is above 0 and there are two ids or more).

    The default store is ordered by generation seed, so this holds out the highest seeds.
    """
    ids = list(ids)
    n_hold = holdout_count(len(ids), holdout_fraction)
    return ids[: len(ids) - n_hold], ids[len(ids) - n_hold :]
