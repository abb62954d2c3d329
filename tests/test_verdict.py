"""The paired statistics over seeds (motionhint.reporting.verdict) on numbers whose answer is known."""

import math

import pytest

from motionhint.reporting.verdict import (HIGHER, LOWER, NO_SEEDS, ONE_SEED, SUM, UNDECIDED, RowRole, comparisons,
                                          compare_rows, relative_changes, row_roles, summed_ate, t_interval,
                                          verdict_word)


def test_textbook_t_interval():
    # 1, 2, 3, 4, 5: mean 3, s = sqrt(2.5); t(0.975, 4) = 2.776 (any t table): 3 +- 2.776 * 1.5811 / sqrt(5)
    iv = t_interval([1, 2, 3, 4, 5])
    assert iv.n == 5 and iv.mean == pytest.approx(3.0)
    assert iv.sd == pytest.approx(math.sqrt(2.5))
    assert iv.half == pytest.approx(2.776 * math.sqrt(2.5) / math.sqrt(5), abs=1e-3)
    assert (iv.lo, iv.hi) == (pytest.approx(1.0367, abs=1e-4), pytest.approx(4.9633, abs=1e-4))
    # two values: t(0.975, 1) = 12.706; a 90 % interval: t(0.95, 4) = 2.132
    two = t_interval([-1.0, 1.0])
    assert two.half == pytest.approx(12.706 * math.sqrt(2) / math.sqrt(2), abs=1e-3)
    assert t_interval([1, 2, 3, 4, 5], level=0.90).half == pytest.approx(2.132 * math.sqrt(0.5), abs=1e-3)
    with pytest.raises(ValueError, match="between 0 and 1"):
        t_interval([1, 2], level=95)


def test_missing_values_and_one_seed():
    assert t_interval([None, float("nan"), 2.0, float("inf")]).n == 1
    one = t_interval([-12.0])
    assert (one.mean, one.lo, one.hi, one.half) == (-12.0, None, None, None)
    assert verdict_word(one) == ONE_SEED
    assert verdict_word(t_interval([])) == NO_SEEDS


def test_verdict_words():
    assert verdict_word(t_interval([-10.0, -11.0, -9.0])) == LOWER
    assert verdict_word(t_interval([10.0, 11.0, 9.0])) == HIGHER
    assert verdict_word(t_interval([-10.0, 5.0, -1.0])) == UNDECIDED
    # a narrow interval that touches 0 is not a verdict either way
    assert verdict_word(t_interval([0.0, 0.0, 0.0])) == UNDECIDED


def test_pairing_cancels_a_common_seed_offset():
    # every seed moves both rows by the same factor (its batch order); the row is 10 % lower on every seed
    offsets = {"0": 0.6, "1": 1.0, "2": 1.9, "3": 0.8, "4": 1.3}
    base = {s: {"09": 60.0 * f, "10": 40.0 * f} for s, f in offsets.items()}
    row = {s: {"09": 54.0 * f, "10": 36.0 * f} for s, f in offsets.items()}
    out = compare_rows("row", "base", row, base, ["09", "10"])
    for q in (SUM, "09", "10"):
        assert out[q].interval.mean == pytest.approx(-10.0)
        assert out[q].interval.half == pytest.approx(0.0, abs=1e-9)
        assert out[q].verdict == LOWER
    # unpaired, the same numbers decide nothing: the seed spread swamps the 10 %
    sums = [summed_ate(a, ["09", "10"]) for a in base.values()], [summed_ate(a, ["09", "10"]) for a in row.values()]
    b, r = t_interval(sums[0]), t_interval(sums[1])
    assert r.hi > b.lo and b.hi > r.lo        # the two intervals overlap


def test_missing_seeds_are_left_out_and_named():
    changes, missing = relative_changes({"0": 9.0, "1": 18.0, "2": None}, {"0": 10.0, "1": 20.0, "3": 5.0})
    assert changes == {"0": pytest.approx(-10.0), "1": pytest.approx(-10.0)}
    assert missing == ("2", "3")
    # a zero reference cannot give a relative change
    assert relative_changes({"0": 1.0}, {"0": 0.0}) == ({}, ("0",))
    # a seed lacking one sequence has no summed ATE, but its other sequence still pairs
    out = compare_rows("r", "b", {"0": {"09": 9.0, "10": None}, "1": {"09": 18.0, "10": 4.0}},
                       {"0": {"09": 10.0, "10": 5.0}, "1": {"09": 20.0, "10": 5.0}}, ["09", "10"])
    assert out[SUM].interval.n == 1 and out[SUM].verdict == ONE_SEED and out[SUM].missing == ("0",)
    assert out[SUM].per_seed == {"1": pytest.approx(100 * (22 - 25) / 25)}
    assert out["09"].interval.n == 2 and out["09"].verdict == LOWER
    assert out[SUM].record()["missing_seeds"] == ["0"]


ABLATIONS = {
    "md-baseline": {"system": "md", "ppnet": "none", "motion_loss": False},
    "md-unpaired": {"system": "md", "ppnet": "unpaired", "threshold": 0.825},
    "md-no_ppnet": {"system": "md", "ppnet": "none", "label_source": "ground_truth"},
    "md-cv_hint": {"system": "md", "ppnet": "none", "label_source": "constant_velocity"},
    "sc-baseline": {"system": "sc", "ppnet": "none", "motion_loss": False},
    "sc-paired": {"system": "sc", "ppnet": "paired"},
}


def test_roles_and_which_rows_are_compared():
    roles = row_roles(ABLATIONS)
    assert roles["md-baseline"] == RowRole("md", "baseline")
    assert roles["md-unpaired"].kind == "ppnet" and roles["md-no_ppnet"].kind == "other"
    assert roles["md-cv_hint"].kind == "cv"
    ates = {r: {"0": {"09": 10.0 + i, "10": 5.0}, "1": {"09": 12.0 + i, "10": 6.0}} for i, r in enumerate(ABLATIONS)}
    got = [(c[SUM].row, c[SUM].reference) for c in comparisons(list(ABLATIONS), roles, ates, ["09", "10"])]
    assert got == [("md-unpaired", "md-baseline"), ("md-no_ppnet", "md-baseline"), ("md-cv_hint", "md-baseline"),
                   ("sc-paired", "sc-baseline"), ("md-unpaired", "md-cv_hint")]   # sc has no cv row: no pair
    # a table without the cv row compares against the baseline only
    got = [(c[SUM].row, c[SUM].reference) for c in comparisons(["md-baseline", "md-unpaired"], roles, ates, ["09"])]
    assert got == [("md-unpaired", "md-baseline")]
    from motionhint.errors import ParamsError

    with pytest.raises(ParamsError, match=r"params.yaml: ablations\.bad: expected a mapping with a 'system'"):
        row_roles({"bad": {"ppnet": "none"}}, "params.yaml")
