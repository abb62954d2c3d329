"""Paired statistics over fine-tuning seeds: the verdict an interval supports. Pure numerics, no I/O.

A fine-tune's seed fixes its batch order and augmentation, and every row of one seed (the baseline and each
MotionHint setup) sees the same batches. The statistic is therefore paired: for each seed ``s`` the relative
change of a row against its reference row *of the same seed*,

    d_s = 100 * (row_s - ref_s) / ref_s     (percent; negative = the row's ATE is lower),

of the ATE summed over the test sequences and of each sequence's ATE. A common seed offset (a seed whose batches
help or hurt every row alike) cancels in ``d_s``. Seeds that one of the two rows lacks are left out and listed.

Over the ``n`` matched seeds: the mean of ``d_s`` and a two-sided Student-t confidence interval,
``mean +- t_{1-(1-level)/2, n-1} * sd / sqrt(n)`` (``sd`` the sample standard deviation, ``ddof=1``; quantile from
``scipy.stats.t``; level 95 % by default). The verdict is the word that interval supports: ``lower`` (the whole
interval below 0), ``higher`` (the whole interval above 0) or ``not distinguishable`` (it holds 0). One seed gives
a change but no interval: verdict ``one seed``; no matched seed: ``no seeds``.

References: every row against its system's baseline (the row with no motion loss), and every PPnet row against
its system's constant-velocity hint row (what PPnet adds over the simplest motion model), paired the same way.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Mapping, Sequence

__all__ = ["LEVEL", "LOWER", "HIGHER", "UNDECIDED", "ONE_SEED", "NO_SEEDS", "Interval", "t_interval",
           "verdict_word", "relative_changes", "summed_ate", "PairedChange", "compare_rows", "RowRole",
           "row_roles", "comparisons", "SUM"]

LEVEL = 0.95
LOWER, HIGHER, UNDECIDED, ONE_SEED, NO_SEEDS = "lower", "higher", "not distinguishable", "one seed", "no seeds"
SUM = "sum"            # the quantity name of the ATE summed over the test sequences


@dataclasses.dataclass(frozen=True)
class Interval:
    """Mean of ``n`` values with a two-sided Student-t interval ``[lo, hi]`` at ``level`` (None below 2 values;
    ``mean`` None for none); ``half`` = the half-width, ``sd`` = the sample standard deviation."""
    mean: float | None
    lo: float | None
    hi: float | None
    n: int
    level: float = LEVEL
    sd: float | None = None

    @property
    def half(self) -> float | None:
        return None if self.lo is None or self.hi is None else (self.hi - self.lo) / 2.0


def _finite(values: Sequence[float | None]) -> list[float]:
    return [float(v) for v in values if v is not None and math.isfinite(float(v))]


def t_interval(values: Sequence[float | None], level: float = LEVEL) -> Interval:
    """The mean of the finite ``values`` and its Student-t interval (see the module notes)."""
    from scipy.stats import t as student_t

    if not 0.0 < level < 1.0:
        raise ValueError(f"confidence level must lie strictly between 0 and 1, got {level}")
    vals = _finite(values)
    n = len(vals)
    if n == 0:
        return Interval(None, None, None, 0, level)
    mean = math.fsum(vals) / n
    if n == 1:
        return Interval(mean, None, None, 1, level)
    sd = math.sqrt(math.fsum((v - mean) ** 2 for v in vals) / (n - 1))
    half = float(student_t.ppf(0.5 + level / 2.0, n - 1)) * sd / math.sqrt(n)
    return Interval(mean, mean - half, mean + half, n, level, sd)


def verdict_word(iv: Interval) -> str:
    """``lower`` / ``higher`` where the interval excludes 0, ``not distinguishable`` where it holds it, ``one
    seed`` / ``no seeds`` where there is no interval."""
    if iv.n == 0 or iv.mean is None:
        return NO_SEEDS
    if iv.lo is None or iv.hi is None:
        return ONE_SEED
    if iv.hi < 0.0:
        return LOWER
    if iv.lo > 0.0:
        return HIGHER
    return UNDECIDED


def relative_changes(row: Mapping[str, float | None], ref: Mapping[str, float | None]
                     ) -> tuple[dict[str, float], tuple[str, ...]]:
    """``({seed: 100 * (row - ref) / ref}, missing)`` over the seeds both hold with a finite value (and a non-zero
    reference); ``missing`` lists, in order, the seeds of either that could not be paired."""
    changes: dict[str, float] = {}
    missing: list[str] = []
    for seed in list(row) + [s for s in ref if s not in row]:
        r, b = row.get(seed), ref.get(seed)
        if r is None or b is None or not math.isfinite(float(r)) or not math.isfinite(float(b)) or float(b) == 0.0:
            missing.append(str(seed))
            continue
        changes[str(seed)] = 100.0 * (float(r) - float(b)) / float(b)
    return changes, tuple(missing)


def summed_ate(per_sequence: Mapping[str, float | None], sequences: Sequence[str]) -> float | None:
    """The ATE summed over ``sequences``; None where one of them has no number."""
    vals = [per_sequence.get(s) for s in sequences]
    if any(v is None or not math.isfinite(float(v)) for v in vals):
        return None
    return math.fsum(float(v) for v in vals)


@dataclasses.dataclass(frozen=True)
class PairedChange:
    """One row against one reference row, on one quantity (``sum`` or a sequence)."""
    row: str
    reference: str
    quantity: str
    per_seed: dict[str, float]           # seed -> relative change (%)
    interval: Interval
    verdict: str
    missing: tuple[str, ...] = ()        # seeds only one of the two rows has

    def record(self) -> dict[str, Any]:
        iv = self.interval
        return {"row": self.row, "reference": self.reference, "quantity": self.quantity,
                "per_seed_pct": dict(self.per_seed), "n": iv.n, "mean_pct": iv.mean, "lo_pct": iv.lo,
                "hi_pct": iv.hi, "sd_pct": iv.sd, "level": iv.level, "verdict": self.verdict,
                "missing_seeds": list(self.missing)}


SeedAtes = Mapping[str, Mapping[str, float | None]]      # seed -> sequence -> ATE (m)


def compare_rows(row: str, reference: str, row_ates: SeedAtes, ref_ates: SeedAtes, sequences: Sequence[str],
                 level: float = LEVEL) -> dict[str, PairedChange]:
    """``{"sum": ..., seq: ...}``: the paired change of ``row`` against ``reference`` over matched seeds, for the
    ATE summed over ``sequences`` and for each sequence's."""
    out: dict[str, PairedChange] = {}
    for quantity in (SUM, *sequences):
        def value(ates: Mapping[str, float | None]) -> float | None:
            return summed_ate(ates, sequences) if quantity == SUM else ates.get(quantity)
        changes, missing = relative_changes({s: value(a) for s, a in row_ates.items()},
                                            {s: value(a) for s, a in ref_ates.items()})
        iv = t_interval(list(changes.values()), level)
        out[quantity] = PairedChange(row, reference, quantity, changes, iv, verdict_word(iv), missing)
    return out


@dataclasses.dataclass(frozen=True)
class RowRole:
    """What a row is for the comparisons: its system and its kind (``baseline``: no motion loss; ``cv``: the
    constant-velocity hint; ``ppnet``: labels from a PPnet; ``other``: any other motion-loss row, e.g. w/o PPnet)."""
    system: str
    kind: str


def row_roles(ablations: Mapping[str, Mapping[str, Any]], where: str | None = None) -> dict[str, RowRole]:
    """Each row's :class:`RowRole` from params ``ablations`` (a row's ``system``, ``motion_loss``, ``label_source``
    and ``ppnet``, with the fine-tuner's defaults: motion loss on, labels from the PPnet). A block without a
    ``system`` is a :class:`~motionhint.errors.ParamsError` naming ``where`` (the params file) and the row."""
    from motionhint.errors import ParamsError

    roles = {}
    for key, row in ablations.items():
        if not isinstance(row, Mapping) or "system" not in row:
            raise ParamsError(f"ablations.{key}: expected a mapping with a 'system'", where)
        source = row.get("label_source", "ppnet")
        if row.get("motion_loss", True) is False:
            kind = "baseline"
        elif source == "constant_velocity":
            kind = "cv"
        elif source == "ppnet" and row.get("ppnet", "none") != "none":
            kind = "ppnet"
        else:
            kind = "other"
        roles[key] = RowRole(str(row["system"]), kind)
    return roles


def comparisons(rows: Sequence[str], roles: Mapping[str, RowRole], seed_ates: Mapping[str, SeedAtes],
                sequences: Sequence[str], level: float = LEVEL) -> list[dict[str, PairedChange]]:
    """Every comparison among ``rows`` (those with ``seed_ates``): each non-baseline row against its system's
    baseline, then each PPnet row against its system's constant-velocity hint row; a reference that is not among
    ``rows`` gives no comparison. Each item is :func:`compare_rows`'s mapping."""
    present = [r for r in rows if r in seed_ates and r in roles]

    def reference(system: str, kind: str) -> str | None:
        return next((r for r in present if roles[r].system == system and roles[r].kind == kind), None)

    out = []
    for against in ("baseline", "cv"):
        for r in present:
            role = roles[r]
            if role.kind == "baseline" or (against == "cv" and role.kind != "ppnet"):
                continue
            ref = reference(role.system, against)
            if ref is not None and ref != r:
                out.append(compare_rows(r, ref, seed_ates[r], seed_ates[ref], sequences, level))
    return out
