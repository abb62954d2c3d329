"""Several fine-tuning seeds: the params, the output layout, the evaluation of every seed and the tables'
mean +- std, on tiny data with real fine-tunes, real evaluations and the real report stage."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from motionhint.config import from_dict
from motionhint.errors import FormatError, ParamsError
from motionhint.finetune.options import FinetuneConfig
from motionhint.reporting.tables import (build_table, load_table_inputs, over_seeds, seed_statistics, to_latex,
                                         to_markdown)
from motionhint.seeds import read_seed_folders, seed_folder, write_seed_index

ROOT = Path(__file__).resolve().parents[1]
H, W = 64, 64


def test_seed_params():
    assert from_dict(FinetuneConfig, {}, "finetune").seed_list(7) == [7]          # null: the top-level seed
    assert from_dict(FinetuneConfig, {"seeds": [2, 0]}, "finetune").seed_list(7) == [2, 0]
    for bad, msg in (([], "at least one"), ([1, 1], "differ"), ([-1], ">= 0")):
        with pytest.raises(ParamsError, match=rf"finetune\.seeds: .*{msg}"):
            from_dict(FinetuneConfig, {"seeds": bad}, "finetune")
    with pytest.raises(ParamsError, match=r"finetune\.seeds"):
        from_dict(FinetuneConfig, {"seeds": "0"}, "finetune")


def test_seed_statistics_and_layout(tmp_path):
    st = seed_statistics([1.0, 2.0, 4.0, None])
    assert st["n"] == 3 and st["mean"] == pytest.approx(7 / 3) and st["std"] == pytest.approx(np.std([1, 2, 4],
                                                                                                    ddof=1))
    assert seed_statistics([3.0]) == {"mean": 3.0, "std": None, "n": 1}
    assert seed_statistics([None, float("nan")]) == {"mean": None, "std": None, "n": 0}
    recs = {0: {"sequences": {"09": {"ate_m": 1.0}}, "mean": {"ate_m": 1.0}},
            5: {"sequences": {"09": {"ate_m": 3.0}}, "mean": {"ate_m": 3.0}}}
    o = over_seeds(recs)
    assert o["seeds"] == [0, 5] and o["sequences"]["09"]["ate_m"]["mean"] == 2.0
    assert o["sequences"]["09"]["t_err_pct"]["n"] == 0
    assert seed_folder(tmp_path, 0, 4) == tmp_path and seed_folder(tmp_path, 1, 4) == tmp_path / "seed-4"
    write_seed_index(tmp_path, [4])
    assert not (tmp_path / "seeds.json").exists() and read_seed_folders(tmp_path) == []
    (tmp_path / "seed-9").mkdir()
    write_seed_index(tmp_path, [4, 9])
    assert read_seed_folders(tmp_path) == [(4, tmp_path), (9, tmp_path / "seed-9")]
    (tmp_path / "seed-9").rmdir()
    with pytest.raises(FormatError, match="seed-9"):
        read_seed_folders(tmp_path)
    (tmp_path / "seeds.json").write_text('{"seeds": [1]}')
    with pytest.raises(FormatError, match="seeds.json"):
        read_seed_folders(tmp_path)


def test_table_shows_mean_and_std_and_marks_changes_beyond_the_spread():
    def m(a, sd):
        return {"t_err_pct": 5.0, "r_err_deg_per_100m": 1.0, "ate_m": a, "n_seeds": 3,
                "std": {"t_err_pct": 0.5, "r_err_deg_per_100m": 0.1, "ate_m": sd}}

    rows = ["monodepth2-baseline", "monodepth2-ground_truth", "monodepth2-unpaired"]
    t = build_table("table1", rows, {"monodepth2-baseline": {"09": m(10.0, 0.5)},
                                     "monodepth2-ground_truth": {"09": m(9.2, 0.4)},      # 0.8 < 0.9: noise
                                     "monodepth2-unpaired": {"09": m(8.0, 0.5)}}, ["09"])  # 2.0 > 1.0
    by = {r.key: r for r in t.rows}
    assert by["monodepth2-ground_truth"].exceeds_spread["09"] is False
    assert by["monodepth2-unpaired"].exceeds_spread["09"] is True
    md = to_markdown(t)
    assert "**8.000** ± 0.500" in md and "-20.0%*" in md and "-8.0% |" in md and "over 3 fine-tuning seeds" in md
    tex = to_latex(t)
    assert r"\textbf{8.000}{\scriptsize$\pm$0.500}" in tex and r"-20.0\%*" in tex


def _stage(name: str, monkeypatch):
    import importlib

    return importlib.import_module(f"stages.{name}")


@pytest.mark.slow
def test_two_seeds_end_to_end(tmp_kitti, tmp_path, monkeypatch):
    """finetune (two rows x two seeds) -> evaluate -> report: different models per seed, mean +- std in the
    table, and the same seeds give the same numbers again."""
    from motionhint.ppnet.checkpoints import save_ppnet
    from motionhint.ppnet.model import PPNet
    from motionhint.ssmvo.systems import SystemConfig, build_system

    torch.set_num_threads(1)
    monkeypatch.setenv("MOTIONHINT_TRACKING", "0")
    monkeypatch.chdir(tmp_path)
    finetune, evaluate, report, fill = (_stage(n, monkeypatch) for n in ("finetune", "evaluate", "report", "fill"))
    root = tmp_kitti({"00": 26, "09": 12}, size=(H, W))
    torch.manual_seed(1)
    pre = tmp_path / "models" / "pretrain"
    build_system("monodepth2", SystemConfig(height=H, width=W)).save(pre / "monodepth2")
    net = PPNet()
    with torch.no_grad():
        net.fn_variance.weight.zero_()
        net.fn_variance.bias.fill_(-20.0)                      # confident: every full window is labelled
    save_ppnet(tmp_path / "models" / "ppnet" / "unpaired", net, {"centralize": True})
    params = {
        "seed": 0, "device": "cpu", "num_threads": 1,
        "dataset": {"root": str(root), "train_sequences": ["00"], "test_sequences": ["09"]},
        "finetune": {"train": {"epochs": 1, "max_steps_per_epoch": 2, "batch_size": 4, "lr": 1e-3},
                     "mlra_samples": 4, "predict_batch": 4, "depth_stride": 4, "fill": "pose", "seeds": [3, 4]},
        "ablations": {"monodepth2-baseline": {"system": "monodepth2", "ppnet": "none", "motion_loss": False},
                      "monodepth2-unpaired": {"system": "monodepth2", "ppnet": "unpaired"}},
        "evaluate": {"align": "7dof", "segment_lengths": [2, 4], "step_size": 1},
        "report": {"tables": {"table1": ["monodepth2-baseline", "monodepth2-unpaired"]},
                   "finetune_metrics_dir": "metrics/models/finetune"},
    }
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(params))

    assert fill.main(["--system", "monodepth2"]) == 0          # the Pose Manager fill stage (seed-independent)

    def run_finetune(row: str, out: str) -> Path:
        assert finetune.main(["--ablation", row, "--out", out, "--metrics", f"metrics/{out}", "--no-progress"]) == 0
        return tmp_path / out / row

    for row in params["ablations"]:
        d = run_finetune(row, "models/finetune")
        assert json.loads((d / "seeds.json").read_text()) == {"seeds": [3, 4], "folders": {"3": ".", "4": "seed-4"}}
        for sub in (d, d / "seed-4"):
            for f in ("pose.pth", "summary.json", "history.json", "trajectories/09.txt", "depth/09.npz"):
                assert (sub / f).is_file(), (sub, f)
        assert json.loads((d / "summary.json").read_text())["seed"] == 3
        assert json.loads((d / "seed-4" / "summary.json").read_text())["seed"] == 4
        a, b = (torch.load(p / "pose.pth", weights_only=True) for p in (d, d / "seed-4"))
        assert any(not torch.equal(a[k], b[k]) for k in a), "two seeds, two different models"
        assert evaluate.main(["--model-dir", str(d), "--name", row]) == 0

    fm = json.loads((tmp_path / "metrics" / "models" / "finetune" / "monodepth2-unpaired.json").read_text())
    assert fm["seed"] == 3 and set(fm["seeds"]) == {"3", "4"} and fm["over_seeds"]["labelled_share"]["n"] == 2
    assert fm["over_seeds"]["label_diagnostics.labelled.label_t_rmse_m"]["n"] == 2
    assert fm["row"] == {"system": "monodepth2", "ppnet": "unpaired", "motion_loss": True, "label_source": "ppnet"}
    assert not any(k.startswith("row.") for k in fm["over_seeds"])
    ev = json.loads((tmp_path / "metrics" / "eval" / "monodepth2-unpaired.json").read_text())
    ates = [ev["seeds"][s]["sequences"]["09"]["ate_m"] for s in ("3", "4")]
    assert ates[0] != ates[1] and ev["sequences"]["09"]["ate_m"] == ates[0]        # top level: the first seed
    st = ev["over_seeds"]["sequences"]["09"]["ate_m"]
    assert st["n"] == 2 and st["mean"] == pytest.approx(np.mean(ates)) and st["std"] == pytest.approx(
        np.std(ates, ddof=1))
    assert (tmp_path / "plots" / "eval" / "monodepth2-unpaired" / "seed-4" / "trajectory_09.csv").is_file()

    assert report.main(["--table", "table1"]) == 0
    md = (tmp_path / "reports" / "table1.md").read_text()
    assert f"{st['mean']:.3f}" in md and f"± {st['std']:.3f}" in md and "over 2 fine-tuning seeds" in md
    # the paired change of the real fine-tunes: each seed's ATE against the same seed's baseline
    base = json.loads((tmp_path / "metrics" / "eval" / "monodepth2-baseline.json").read_text())["seeds"]
    unp = ev["seeds"]
    changes = [100 * (unp[s]["sequences"]["09"]["ate_m"] - base[s]["sequences"]["09"]["ate_m"])
               / base[s]["sequences"]["09"]["ate_m"] for s in unp]
    paired = next(line for line in md.splitlines() if line.startswith("| MonoDepth2 + PPnet (Unpaired Pose) | Mono"))
    assert "| 2 |" in paired and paired.split(" | ")[-2].startswith(f"{np.mean(changes):+.1f} %")
    assert "±" in (tmp_path / "reports" / "table1.tex").read_text().replace(r"$\pm$", "±")

    # the same seeds again: the same models and the same numbers
    again = run_finetune("monodepth2-unpaired", "models/again")
    first = tmp_path / "models" / "finetune" / "monodepth2-unpaired"
    for sub in (".", "seed-4"):
        assert (again / sub / "trajectories" / "09.txt").read_text() == (first / sub / "trajectories" / "09.txt").read_text()
        h1, h2 = (json.loads((p / sub / "history.json").read_text()) for p in (first, again))
        assert h1 == h2
    m2 = json.loads((tmp_path / "metrics" / "models" / "again" / "monodepth2-unpaired.json").read_text())
    def untimed(m):
        return {k: v for k, v in m["over_seeds"].items() if "seconds" not in k}

    assert untimed(m2) == untimed(fm) and m2["label_diagnostics"] == fm["label_diagnostics"]


def test_study_profile_runs_five_seeds_from_longer_pretraining(tmp_path):
    from motionhint.profiles import apply_profile

    out = tmp_path / "params.yaml"
    apply_profile(ROOT, "study", ROOT / "params.yaml", out)
    p = yaml.safe_load(out.read_text())
    default = yaml.safe_load((ROOT / "params.yaml").read_text())
    assert p["finetune"]["seeds"] == [0, 1, 2, 3, 4] and p["report"]["profile"] == "study"
    cfg = from_dict(FinetuneConfig, p["finetune"], "finetune")
    assert cfg.seed_list(p["seed"]) == [0, 1, 2, 3, 4]
    # the default's fine-tune (longer ones did not fit the study's 2 hours) with MLRA's update at the same share of
    # it, pre-training 2x as long
    assert p["finetune"]["train"]["max_steps_per_epoch"] == default["finetune"]["train"]["max_steps_per_epoch"]
    steps, batch = p["finetune"]["train"]["max_steps_per_epoch"], p["finetune"]["train"]["batch_size"]
    assert p["finetune"]["mlra_samples"] / (steps * batch) == \
        default["finetune"]["mlra_samples"] / (default["finetune"]["train"]["max_steps_per_epoch"] * batch)
    assert p["pretrain"]["common"]["train"]["epochs"] == 2 * default["pretrain"]["common"]["train"]["epochs"]
    # the rest of the study's settings are the default's (the statistics change how results are reported)
    for section in ("ablations", "ppnet", "evaluate", "dataset"):
        assert p[section] == default[section], section
    for table in ("table1", "table2"):
        assert all(r in p["ablations"] for r in p["report"]["tables"][table])
