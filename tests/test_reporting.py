import json
from pathlib import Path

import pytest

from motionhint.errors import FormatError
from motionhint.reporting.tables import build_table, load_table_inputs, paper_numbers, to_latex, to_markdown

ROWS = ["monodepth2-baseline", "monodepth2-ground_truth", "monodepth2-paired", "monodepth2-unpaired"]


def _m(t, r, a):
    return {"t_err_pct": t, "r_err_deg_per_100m": r, "ate_m": a}


def measured():
    return {
        "monodepth2-baseline": {"09": _m(10.0, 3.0, 50.0), "10": _m(9.0, 4.0, 20.0)},
        "monodepth2-ground_truth": {"09": _m(8.0, 2.5, 40.0), "10": _m(9.5, 3.5, 18.0)},
        "monodepth2-paired": {"09": _m(9.0, 2.0, 45.0), "10": _m(8.0, 3.9, 25.0)},
        "monodepth2-unpaired": {"09": _m(12.0, 3.5, 55.0), "10": _m(7.0, 3.0, 10.0)},
    }


def test_ranks_and_changes():
    t = build_table("table1", ROWS, measured())
    by = {r.key: r for r in t.rows}
    assert by["monodepth2-ground_truth"].rank["09"] == [1, 2, 1]
    assert by["monodepth2-paired"].rank["09"] == [2, 1, 2]
    assert by["monodepth2-unpaired"].rank["10"] == [1, 1, 1]
    assert by["monodepth2-baseline"].ate_change_pct["09"] == 0.0
    assert by["monodepth2-ground_truth"].ate_change_pct["09"] == pytest.approx(-20.0)
    assert by["monodepth2-unpaired"].ate_change_pct["10"] == pytest.approx(-50.0)
    # the paper's block carries the paper's numbers, with its own relative change
    pby = {r.key: r for r in t.paper_rows}
    assert pby["monodepth2-unpaired"].values["09"] == [11.562, 2.601, 54.456]
    assert pby["monodepth2-unpaired"].ate_change_pct["09"] == pytest.approx(100 * (54.456 - 68.180) / 68.180)


def test_markdown_and_latex_render_every_cell():
    t = build_table("table1", ROWS, measured())
    md = to_markdown(t, "Data: test")
    assert "**8.000**" in md and "<u>9.000</u>" in md
    assert "MonoDepth2 + PPnet (Unpaired Pose)" in md
    assert "-20.0%" in md
    tex = to_latex(t)
    assert r"\textbf{8.000}" in tex and r"\underline{9.000}" in tex
    assert tex.count(r"\\") >= 2 + 2 * len(ROWS)


def test_table3_paper_crosses():
    rows = paper_numbers()["tables"]["table3"]["rows"]
    assert rows["monodepth2-no_centralization"]["09"] is None
    t = build_table("table3", list(rows), {})
    md = to_markdown(t)
    assert "×" in md


def test_load_inputs_errors(tmp_path):
    with pytest.raises(FormatError, match="monodepth2-baseline"):
        load_table_inputs(tmp_path, ["monodepth2-baseline"])
    (tmp_path / "monodepth2-baseline.json").write_text("{bad")
    with pytest.raises(FormatError, match="invalid JSON"):
        load_table_inputs(tmp_path, ["monodepth2-baseline"])
    (tmp_path / "monodepth2-baseline.json").write_text(json.dumps({"sequences": {"09": _m(1, 2, 3)}}))
    assert load_table_inputs(tmp_path, ["monodepth2-baseline"])["monodepth2-baseline"]["09"]["ate_m"] == 3


def _record(share, to_pred_t, to_pred_r, w2, motion_share, conf=0.9):
    return {"labelled_share": share, "mean_confidence": None if share == 0 else conf,
            "mlra_weights": [1.0 - w2, w2], "motion_loss_share": motion_share,
            "label_diagnostics": {"labelled": {"label_to_pred_t": to_pred_t, "label_to_pred_r": to_pred_r}}
            if share else None}


def test_label_diagnostics_under_the_table(tmp_path):
    from motionhint.reporting.tables import diagnostics_markdown, load_finetune_records

    t = build_table("table1", ROWS, measured())
    one = {"monodepth2-baseline": _record(0.0, None, None, 0.5, 0.0),
           "monodepth2-ground_truth": _record(0.8, 1.12, 1.23, 0.887, 0.376),
           "monodepth2-paired": None}
    # several seeds: mean +- std of each seed's value (the record's first seed at its top level, as finetune writes)
    seeds = {"0": _record(0.82, 1.04, 1.15, 0.93, 0.33), "1": _record(0.70, 1.06, 1.17, 0.95, 0.35)}
    one["monodepth2-unpaired"] = {**seeds["0"], "seeds": seeds}
    md = diagnostics_markdown(t, one)
    lines = {line.split(" | ")[0].strip("| "): line for line in md.splitlines() if line.startswith("| Mono")}
    assert set(lines) == {"MonoDepth2 (Baseline)", "MonoDepth2 + PPnet (Ground Truth)",
                          "MonoDepth2 + PPnet (Unpaired Pose)"}        # paired: no record, no line
    assert lines["MonoDepth2 (Baseline)"] == "| MonoDepth2 (Baseline) | 0 % | – | – | – | – | – |"
    assert lines["MonoDepth2 + PPnet (Ground Truth)"] == \
        "| MonoDepth2 + PPnet (Ground Truth) | 80 % | 0.900 | 1.12 | 1.23 | 0.887 | 37.6 % |"
    assert "| 76 ± 8 % | 0.900 ± 0.000 | 1.05 ± 0.01 | 1.16 ± 0.01 | 0.940 ± 0.014 | 34.0 ± 1.4 % |" in \
        lines["MonoDepth2 + PPnet (Unpaired Pose)"]
    assert md.startswith("#### What the fine-tunes record about their labels")
    assert diagnostics_markdown(t, {}) == ""
    # the stage's reader: absent files are None, a broken one names its file
    (tmp_path / "monodepth2-baseline.json").write_text(json.dumps(one["monodepth2-baseline"]))
    (tmp_path / "monodepth2-paired.json").write_text("{not json")
    assert load_finetune_records(tmp_path, ["monodepth2-baseline", "monodepth2-unpaired"]) == \
        {"monodepth2-baseline": one["monodepth2-baseline"], "monodepth2-unpaired": None}
    with pytest.raises(FormatError, match="monodepth2-paired.json"):
        load_finetune_records(tmp_path, ["monodepth2-paired"])


def _eval_record(per_seed):
    """An evaluate stage's record of several seeds (only the figures the report reads)."""
    seeds = {s: {"sequences": {q: _m(1.0, 1.0, a) for q, a in ates.items()}, "mean": {}, "pooled": {}}
             for s, ates in per_seed.items()}
    first = next(iter(seeds.values()))
    return {"sequences": first["sequences"], "seeds": seeds, "over_seeds": {}}


def test_paired_verdict_block(tmp_path):
    from motionhint.reporting.tables import (load_seed_ates, several_seeds, verdict_latex, verdict_markdown,
                                             verdict_record)
    from motionhint.reporting.verdict import comparisons, row_roles

    rows = ["monodepth2-baseline", "monodepth2-unpaired", "monodepth2-cv_hint"]
    offsets = {"0": 1.0, "1": 1.5, "2": 0.7}
    # unpaired: exactly 20 % lower on every seed; cv hint: +10 / -10 / 0 % (no verdict)
    ates = {"monodepth2-baseline": {s: {"09": 50 * f, "10": 30 * f} for s, f in offsets.items()},
            "monodepth2-unpaired": {s: {"09": 40 * f, "10": 24 * f} for s, f in offsets.items()},
            "monodepth2-cv_hint": {"0": {"09": 55.0, "10": 33.0}, "1": {"09": 67.5, "10": 40.5},
                                   "2": {"09": 35.0, "10": 21.0}}}
    for r, a in ates.items():
        (tmp_path / f"{r}.json").write_text(json.dumps(_eval_record(a)))
    seed_ates = load_seed_ates(tmp_path, rows + ["monodepth2-paired"])     # an absent row is left out
    assert set(seed_ates) == set(rows) and seed_ates["monodepth2-unpaired"]["1"]["09"] == pytest.approx(60.0)
    assert several_seeds(seed_ates)
    roles = row_roles({"monodepth2-baseline": {"system": "monodepth2", "motion_loss": False},
                       "monodepth2-unpaired": {"system": "monodepth2", "ppnet": "unpaired"},
                       "monodepth2-cv_hint": {"system": "monodepth2", "label_source": "constant_velocity"}})
    comps = comparisons(rows, roles, seed_ates, ["09", "10"])
    md = verdict_markdown(comps, ["09", "10"])
    lines = [line for line in md.splitlines() if line.startswith("| MonoDepth2")]
    assert lines[0] == ("| MonoDepth2 + PPnet (Unpaired Pose) | MonoDepth2 (Baseline) | 3 | -20.0 % [-20.0, -20.0] "
                        "| -20.0 % [-20.0, -20.0] | -20.0 % [-20.0, -20.0] | **lower** |")
    # +10, +0, -10 over three seeds: mean 0, sd 10, 4.303 * 10 / sqrt(3) = 24.8
    assert lines[1].endswith("| +0.0 % [-24.8, +24.8] | not distinguishable |")
    assert lines[2].startswith("| MonoDepth2 + PPnet (Unpaired Pose) | MonoDepth2 + constant-velocity hint")
    assert "Student-t" in md
    tex = verdict_latex(comps, ["09", "10"], "table3")
    assert r"\textbf{lower}" in tex and tex.count(r"\\") >= 4 and "tab:table3-paired" in tex
    rec = verdict_record(comps, ["09", "10"])
    assert rec["comparisons"][0]["sum"]["verdict"] == "lower" and rec["comparisons"][0]["sum"]["n"] == 3
    # one seed: the records have no "seeds"; every row is under the seed "-", and no verdict block is made
    (tmp_path / "one.json").write_text(json.dumps({"sequences": {"09": _m(1, 2, 3)}}))
    assert load_seed_ates(tmp_path, ["one"]) == {"one": {"-": {"09": 3.0}}}
    assert not several_seeds(load_seed_ates(tmp_path, ["one"]))
    assert verdict_markdown([], ["09"]) == "" and verdict_latex([], ["09"], "t") == ""
    (tmp_path / "bad.json").write_text(json.dumps({"sequences": {}, "seeds": {"0": {"mean": {}}}}))
    with pytest.raises(FormatError, match=r"seeds\.0\.sequences"):
        load_seed_ates(tmp_path, ["bad"])


def test_roles_come_from_the_fine_tune_records():
    from motionhint.reporting.tables import record_roles
    from motionhint.reporting.verdict import RowRole

    recs = {"a": {"row": {"system": "monodepth2", "ppnet": "none", "motion_loss": False, "label_source": "ppnet"}},
            "b": {"row": {"system": "scdepth", "ppnet": "none", "motion_loss": True,
                          "label_source": "constant_velocity"}},
            "old": {"labelled_share": 0.5}, "none": None}
    assert record_roles(recs) == {"a": RowRole("monodepth2", "baseline"), "b": RowRole("scdepth", "cv")}
    with pytest.raises(FormatError, match=r"metrics/finetune/bad\.json: 'row' must be a mapping"):
        record_roles({"bad": {"row": {"ppnet": "none"}}}, Path("metrics/finetune"))
