"""Each fine-tune depends on the PPnet it uses and on no other: a row whose labels come from PPnet variant v has
models/ppnet/v among its deps (and ppnet@v upstream), a row that loads none (``ppnet: none``: the baselines, w/o
PPnet, cv_hint) has only the unchanging marker models/ppnet/none, so no PPnet and no trajectory import is
upstream of it. Checked on the DAG that DVC resolves from dvc.yaml and each profile's params.yaml, and the stage
refuses a row whose ``ppnet`` disagrees with what it loads.
"""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import networkx as nx
import pytest
import yaml

from motionhint.config import from_dict
from motionhint.errors import ParamsError
from motionhint.finetune.options import NO_PPNET, AblationConfig
from motionhint.ppnet.params import parse_ppnet_params
from motionhint.profiles import apply_profile

ROOT = Path(__file__).resolve().parents[1]
PROFILES = ("default", "smoke", "paper", "study")
MARKER = f"models/ppnet/{NO_PPNET}"


def _resolved(tmp_path: Path, profile: str) -> tuple[dict, dict[str, object], nx.DiGraph]:
    """The profile's params and the stages DVC resolves from dvc.yaml with them (name -> stage), and its DAG."""
    from dvc.repo import Repo

    proj = tmp_path / profile
    proj.mkdir()
    shutil.copy2(ROOT / "dvc.yaml", proj / "dvc.yaml")
    apply_profile(ROOT, profile, ROOT / "params.yaml", proj / "params.yaml")
    Repo.init(str(proj), no_scm=True).close()
    repo = Repo(str(proj))
    stages = {s.name: s for s in repo.index.stages}
    graph = repo.index.graph
    repo.close()
    return yaml.safe_load((proj / "params.yaml").read_text()), stages, graph


def _upstream(graph: nx.DiGraph, stage) -> set[str]:
    """Names of the stages ``stage`` depends on, directly or not (DVC's edges point from a stage to its deps')."""
    return {s.name for s in nx.descendants(graph, stage)}


def test_the_marker_is_tracked_and_the_outputs_beside_it_ignored():
    tracked = subprocess.run(["git", "ls-files", "--error-unmatch", MARKER], cwd=ROOT, capture_output=True, text=True)
    assert tracked.returncode == 0, f"{MARKER} must be tracked by git (a fresh clone needs it): {tracked.stderr}"
    outs = ["models/ppnet/unpaired", "models/ppnet/unpaired/ppnet.pth", "models/finetune/x", "models/fill/x"]
    ignored = subprocess.run(["git", "check-ignore", *outs, MARKER], cwd=ROOT, capture_output=True, text=True)
    assert ignored.stdout.split() == outs, "the stages' outputs stay git-ignored, the marker is not"


@pytest.mark.parametrize("profile", PROFILES)
def test_every_fine_tune_depends_on_exactly_the_ppnet_it_uses(tmp_path, profile):
    params, stages, graph = _resolved(tmp_path, profile)
    variants = set(parse_ppnet_params(params["ppnet"]).variants)
    assert NO_PPNET not in variants
    ppnet_outs = {}
    for v in variants:
        outs = [str(o.def_path) for o in stages[f"ppnet@{v}"].outs]
        assert f"models/ppnet/{v}" in outs
        ppnet_outs[f"models/ppnet/{v}"] = v
    writers = {str(o.def_path): name for name, st in stages.items() for o in st.outs}
    assert MARKER not in writers, f"{writers.get(MARKER)} writes {MARKER}"
    users = {False: [], True: []}
    for name, spec in params["ablations"].items():
        row = from_dict(AblationConfig, spec, f"ablations.{name}")
        st = stages[f"finetune@{name}"]
        deps = {str(d.def_path) for d in st.deps}
        on_ppnet = {d for d in deps if d.startswith("models/ppnet/")}
        up = _upstream(graph, st)
        if row.uses_ppnet:
            assert on_ppnet == {f"models/ppnet/{row.ppnet}"} and row.ppnet in variants, (profile, name, on_ppnet)
            assert {s for s in up if s.startswith("ppnet@")} == {f"ppnet@{row.ppnet}"}, (profile, name)
        else:
            assert on_ppnet == {MARKER}, (profile, name, on_ppnet)
            assert not {s for s in up if s.startswith(("ppnet@", "import_trajectories@"))}, (profile, name, up)
        assert not on_ppnet & set(ppnet_outs) - {f"models/ppnet/{row.ppnet}"}
        users[row.uses_ppnet].append(name)
    # the default rows of the paper's tables: both kinds exist on every profile
    assert {"monodepth2-baseline", "scdepth-baseline", "monodepth2-no_ppnet", "monodepth2-cv_hint",
            "scdepth-cv_hint"} <= set(users[False]), (profile, users)
    assert {"monodepth2-unpaired", "scdepth-unpaired", "monodepth2-paired", "monodepth2-ground_truth"} <= set(
        users[True]), (profile, users)


def test_a_row_naming_a_ppnet_it_does_not_load_is_refused():
    ok = from_dict(AblationConfig, {"system": "monodepth2", "ppnet": "none", "motion_loss": False}, "ablations.b")
    assert not ok.uses_ppnet
    for spec, why in (({"motion_loss": False}, "motion_loss: false"),
                      ({"label_source": "ground_truth"}, "label_source: ground_truth"),
                      ({"label_source": "constant_velocity"}, "label_source: constant_velocity")):
        with pytest.raises(ParamsError, match=rf"ablations\.x\.ppnet: 'unpaired', but the row loads no PPnet "
                                              rf"\({why}\): set it to 'none'"):
            from_dict(AblationConfig, {"system": "monodepth2", "ppnet": "unpaired", **spec}, "ablations.x")
    with pytest.raises(ParamsError, match=r"ablations\.x\.ppnet: 'none', but the row's labels come from PPnet"):
        from_dict(AblationConfig, {"system": "monodepth2", "ppnet": "none"}, "ablations.x")
    variant = {"setup": [{"source": "ground_truth", "sequences": ["00"]}]}
    with pytest.raises(ParamsError, match=r"ppnet\.variants: 'none' is reserved"):
        parse_ppnet_params({"variants": {"none": variant}})


def test_the_stage_refuses_a_mismatch_before_it_writes(tmp_path, monkeypatch, capsys):
    """`dvc exp run -S ablations.<baseline>.ppnet=unpaired` (or a label_source switch that keeps the PPnet) stops
    with the key, the reason and the fix, and writes nothing."""
    monkeypatch.syspath_prepend(str(ROOT / "stages"))
    monkeypatch.setenv("MOTIONHINT_TRACKING", "0")
    import finetune as stage

    params = {"seed": 0, "device": "cpu", "num_threads": 1,
              "dataset": {"root": str(tmp_path / "none"), "train_sequences": ["00"], "test_sequences": ["09"]},
              "finetune": {},
              "ablations": {"md-baseline": {"system": "monodepth2", "ppnet": "unpaired", "motion_loss": False},
                            "md-cv": {"system": "monodepth2", "ppnet": "unpaired", "label_source": "constant_velocity"},
                            "md-unpaired": {"system": "monodepth2", "ppnet": "none"}}}
    pfile = tmp_path / "params.yaml"
    pfile.write_text(yaml.safe_dump(params))
    out = tmp_path / "out"
    for row, msg in (("md-baseline", "ablations.md-baseline.ppnet: 'unpaired', but the row loads no PPnet"),
                     ("md-cv", "ablations.md-cv.ppnet: 'unpaired', but the row loads no PPnet"),
                     ("md-unpaired", "ablations.md-unpaired.ppnet: 'none', but the row's labels come from PPnet")):
        rc = stage.main(["--ablation", row, "--params", str(pfile), "--out", str(out), "--no-progress",
                         "--pretrain", str(tmp_path / "pre"), "--metrics", str(tmp_path / "metrics")])
        err = capsys.readouterr().err
        assert rc == 2 and msg in err, err
        assert "params.yaml" in err
    assert not out.exists() and not (tmp_path / "metrics").exists()
