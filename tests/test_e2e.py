"""The whole DAG under test (smoke profile), in a fresh git + DVC copy of the project.

Marked slow: CI runs it; `make test-fast` skips it.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from dag_closure import data_dep_problems, params_problems
from e2e_project import ROOT, changed_stages, make_copy, publish_reference, reference_lock, sh, stage_names
from e2e_project import env_for as _env
from readme_blocks import readme_blocks
from mlflow_server import mlflow_server
from motionhint.config import PARAMS_LOG_ENV
from motionhint.stage import READS_LOG_ENV
from motionhint.tracking.runs import stage_runs

pytestmark = pytest.mark.slow


def params_log(proj: Path) -> Path:
    return proj.parent / "params_read.jsonl"


def reads_log(proj: Path) -> Path:
    return proj.parent / "files_read.jsonl"


def declared_data(cwd: Path) -> tuple[dict[str, list[str]], dict[str, list[str]]]:
    """``({stage: its data deps}, {stage: its outputs})`` as DVC resolves dvc.yaml, absolute paths (data deps: the
    deps that are neither params nor code under src/ and stages/)."""
    from dvc.dependency.param import ParamsDependency
    from dvc.repo import Repo

    code = (str(cwd / "src") + "/", str(cwd / "stages") + "/")
    with Repo(str(cwd)) as repo:
        deps = {st.name: [str(d.fs_path) for d in st.deps if not isinstance(d, ParamsDependency)
                          and not str(d.fs_path).startswith(code)] for st in repo.index.stages}
        outs = {st.name: [str(o.fs_path) for o in st.outs] for st in repo.index.stages}
    return deps, outs


def declared_params(cwd: Path) -> dict[str, list[str]]:
    """``{stage: the params keys it declares}`` as DVC resolves dvc.yaml."""
    from dvc.dependency.param import ParamsDependency
    from dvc.repo import Repo

    with Repo(str(cwd)) as repo:
        return {st.name: [k for d in st.deps if isinstance(d, ParamsDependency) for k in (d.params or [])]
                for st in repo.index.stages}


def dry_run(cwd: Path, *args: str) -> set[str]:
    out = sh([sys.executable, "-m", "dvc", "repro", "--dry", *args], cwd).stdout
    return set(re.findall(r"Running stage '([^']+)'", out))


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    proj = make_copy(tmp_path_factory.mktemp("e2e") / "proj")
    work = tmp_path_factory.mktemp("mlflow")
    # the session's reference run (tests/test_e2e_repro.py compares a second run from scratch with it): its
    # lock is held while the DAG runs, so that test waits for these results instead of making its own
    with reference_lock(tmp_path_factory) as ref, mlflow_server(work) as url:
        # every stage records the params keys and the files it reads (test_stage_params_are_the_keys_they_read,
        # test_stage_data_deps_are_the_files_they_read)
        r = sh([sys.executable, "-m", "dvc", "repro"], proj,
               env=_env({"MLFLOW_TRACKING_URI": url, PARAMS_LOG_ENV: str(params_log(proj)),
                         READS_LOG_ENV: str(reads_log(proj))}))
        runs = stage_runs(url)
        # a snapshot of the results of the first run, before later tests change the workspace
        snap = publish_reference(ref, proj)
    return proj, r, runs, snap


def test_every_table_and_figure_has_numbers(smoke):
    proj, _, _, _ = smoke
    params = yaml.safe_load((proj / "params.yaml").read_text())
    for name, rows in params["report"]["tables"].items():
        md = (proj / "reports" / f"{name}.md").read_text()
        ours = md.split("#### This pipeline")[1].split("####")[0]
        body = [line for line in ours.splitlines() if line.startswith("|")][2:]
        assert len(body) == len(rows)
        for line in body:
            cells = [c.strip() for c in line.strip("|").split("|")][2:8]
            for c in cells:
                assert re.fullmatch(r"(\*\*|<u>)?-?\d+\.\d+(\*\*|</u>)?", c), f"{name}: cell {c!r} in {line}"
        assert (proj / "reports" / f"{name}.tex").read_text().count("\\textbf") >= 6
    for fig in ("synthetic_preview.png", "fig1_trajectories.png", "training_curves.png", "ppnet_unpaired.png"):
        assert (proj / "reports" / "figures" / fig).stat().st_size > 1000, fig
    assert "table1" in (proj / "reports" / "README.md").read_text()


def test_mlflow_has_a_run_for_every_stage(smoke):
    proj, _, runs, _ = smoke
    names = set(stage_names(proj))
    logged = {r["tags"].get("motionhint.dvc_stage") for r in runs if r["tags"].get("motionhint.kind") == "stage"}
    assert names <= logged, f"stages without an MLflow run: {sorted(names - logged)}"
    parents = [r for r in runs if r["tags"].get("motionhint.kind") == "pipeline"]
    assert len(parents) == 1
    for r in runs:
        if r["tags"].get("motionhint.kind") == "stage":
            assert r["tags"]["mlflow.parentRunId"] == parents[0]["run_id"]
            assert r["tags"]["motionhint.git_commit"] != "unknown"
            assert len(r["tags"]["motionhint.params_hash"]) == 12
    ft = [r for r in runs if r["tags"].get("motionhint.stage") == "finetune"]
    assert {r["tags"]["motionhint.ablation"] for r in ft} == set(
        yaml.safe_load((proj / "params.yaml").read_text())["ablations"])
    ev = [r for r in runs if r["tags"].get("motionhint.stage") == "evaluate"]
    assert any(k.endswith("ate_m") for r in ev for k in r["metrics"])


def test_stage_params_are_the_keys_they_read(smoke):
    """Each stage declares exactly the params it reads (recorded by the strict loader while the DAG ran)."""
    proj, _, _, _ = smoke
    read: dict[str, set[str]] = {}
    for line in params_log(proj).read_text().splitlines():
        rec = json.loads(line)
        if rec["stage"]:                 # the stage's own process (DVC_STAGE); not e.g. a nested tool
            read.setdefault(rec["stage"], set()).update(rec["keys"])
    declared = declared_params(proj)
    assert set(read) == set(declared), f"stages without a record: {sorted(set(declared) - set(read))}"
    params = yaml.safe_load((proj / "params.yaml").read_text())
    problems = [p for stage in sorted(declared) for p in params_problems(stage, declared[stage], read[stage], params)]
    assert problems == []


def test_stage_data_deps_are_the_files_they_read(smoke):
    """Each stage's data deps cover every file it read that another stage wrote (the dataset included), and it
    read something under each of them (recorded by the stage processes' audit hook while the DAG ran)."""
    proj, _, _, _ = smoke
    read: dict[str, set[str]] = {}
    for line in reads_log(proj).read_text().splitlines():
        rec = json.loads(line)
        if rec["stage"]:
            read.setdefault(rec["stage"], set()).update(rec["reads"])
    deps, outs = declared_data(proj)
    assert set(read) == set(deps), f"stages without a record: {sorted(set(deps) - set(read))}"
    produced = [o for stage_outs in outs.values() for o in stage_outs]
    problems = {p for stage in sorted(deps)
                for p in data_dep_problems(stage, deps[stage], outs[stage], produced, read[stage])}
    params = yaml.safe_load((proj / "params.yaml").read_text())
    # Known and accepted, as dvc.yaml says: models/ppnet/none is the committed placeholder that the rows without a
    # PPnet name (nothing writes it, so no PPnet retraining reruns them); and DVC's foreach cannot leave a dep
    # out of one item, so the rows without a motion loss depend on their system's fill without reading it (a
    # new fill reruns them; their numbers cannot move).
    accepted = {f"finetune@{a}: dep {proj / 'models/ppnet/none'} is never read (needless reruns)"
                for a, row in params["ablations"].items() if row["ppnet"] == "none"}
    accepted |= {f"finetune@{a}: dep {proj / 'models/fill' / row['system']} is never read (needless reruns)"
                 for a, row in params["ablations"].items() if row.get("motion_loss", True) is False}
    assert problems - accepted == set()
    # what the check rests on: the fine-tunes read the frames, the evaluations the depth maps of the test sequences
    ft = read["finetune@monodepth2-unpaired"]
    assert any(r.endswith(".png") and "/image_2/" in r for r in ft)
    assert any("/sequences/09/depth_2/" in r for r in read["evaluate@monodepth2-unpaired"])


def test_second_repro_runs_nothing(smoke):
    proj, _, _, _ = smoke
    r = sh([sys.executable, "-m", "dvc", "repro"], proj)
    assert "Running stage" not in r.stdout
    assert changed_stages(proj) == set()


def test_readme_commands_run_as_typed(smoke):
    """The README's blocks, run literally in a fresh shell whose PATH has no environment but what the README sets."""
    proj, _, _, _ = smoke
    venv = Path(sys.executable).parent.parent
    (proj / ".venv").symlink_to(venv)                 # what `make run` leaves in a clone
    path = "/usr/local/bin:/usr/bin:/bin"
    assert shutil.which("dvc", path=path) is None and shutil.which("motionhint", path=path) is None
    blocks = readme_blocks((ROOT / "README.md").read_text())
    script = "set -e\n" + "\n".join(f"echo '== README.md:{line}'\n{code}" for line, code in blocks) + "\n"
    env = {"PATH": path, "HOME": str(proj.parent), "LANG": "C.UTF-8", "PYTHONHASHSEED": "0",
           # the environment's editable install of this clone (the shared test environment installs another tree)
           "PYTHONPATH": str(proj / "src"),
           **{k: v for k, v in _env().items() if k.startswith("GIT_")}}
    r = subprocess.run(["bash", "--noprofile", "--norc", "-c", script], cwd=proj, env=env, capture_output=True,
                       text=True, timeout=3600)
    assert r.returncode == 0, f"STDOUT:\n{r.stdout[-6000:]}\nSTDERR:\n{r.stderr[-6000:]}"
    out = r.stdout
    assert "Running stage 'finetune@monodepth2-unpaired'" in out          # the experiment ran its branch
    assert "my-threshold" in out and "metrics/eval/monodepth2-unpaired.json" in out
    assert (proj / "dvc_plots" / "index.html").stat().st_size > 1000
    assert "['11', '12', '13'" in out                                    # the import report's kept sequences
    assert changed_stages(proj) == set()


def _branch_of(proj: Path, source: str) -> set[str]:
    """What swapping ``source`` must rerun: its import, the PPnets whose setup names it, the rows that use those
    PPnets (fine-tune and evaluation), the tables listing those rows, and figures if a table lists one of them."""
    from motionhint.config import from_dict
    from motionhint.finetune.options import AblationConfig

    params = yaml.safe_load((proj / "params.yaml").read_text())
    variants = {v for v, spec in params["ppnet"]["variants"].items() if any(e["source"] == source for e in spec["setup"])}
    parsed = {a: from_dict(AblationConfig, row, f"ablations.{a}") for a, row in params["ablations"].items()}
    rows = {a for a, row in parsed.items() if row.uses_ppnet and row.ppnet in variants}
    # a row that names a PPnet uses it: the baselines, w/o PPnet and cv_hint name none (AblationConfig refuses more)
    assert rows == {a for a, row in parsed.items() if row.ppnet in variants}
    tables = {t for t, tab_rows in params["report"]["tables"].items() if set(tab_rows) & rows}
    # figures: the verdict over seeds reads the records of every row of the tables
    table_rows = {r for tab_rows in params["report"]["tables"].values() for r in tab_rows}
    return ({f"import_trajectories@{source}"} | {f"ppnet@{v}" for v in variants} | {f"finetune@{a}" for a in rows}
            | {f"evaluate@{a}" for a in rows} | {f"report@{t}" for t in tables}
            | ({"figures"} if rows & table_rows else set()))


@pytest.mark.parametrize("source", ["orbslam2_paired", "orbslam2_unpaired"])
def test_swapping_a_source_reruns_exactly_its_branch(smoke, source):
    """Point one trajectory source at a copy of its files with different content: DVC names that source's import and
    its branch downstream (the fine-tunes that use its PPnets), and nothing of the other source's or the
    ground-truth branch, nor any row that uses no PPnet (baselines, w/o PPnet, cv_hint)."""
    proj, _, _, _ = smoke
    params_path = proj / "params.yaml"
    original = params_path.read_text()
    params = yaml.safe_load(original)
    src = params["trajectories"]["sources"][source]
    mine = proj.parent / f"my_slam_{source}"
    shutil.rmtree(mine, ignore_errors=True)
    shutil.copytree(proj / src["path"], mine)
    seq = src["sequences"][0]
    kf = mine / src["pattern"].format(seq=seq)
    lines = kf.read_text().splitlines()
    kf.write_text("\n".join(lines[:-1]) + "\n")            # another run: its last keyframe lost
    params["trajectories"]["sources"][source]["path"] = str(mine)
    params_path.write_text(json.dumps(params, indent=1))
    no_ppnet = [a for a, row in params["ablations"].items() if row["ppnet"] == "none"]
    assert {"monodepth2-baseline", "scdepth-baseline", "monodepth2-no_ppnet", "monodepth2-cv_hint",
            "scdepth-cv_hint"} <= set(no_ppnet)
    try:
        assert changed_stages(proj) == {f"import_trajectories@{source}"}
        assert dry_run(proj) == {f"import_trajectories@{source}"}
        expected = _branch_of(proj, source)
        assert "ppnet@ground_truth" not in expected and len(expected) > 6
        if source == "orbslam2_unpaired":
            assert {"finetune@monodepth2-unpaired", "finetune@scdepth-unpaired", "finetune@monodepth2-no_mlra",
                    "evaluate@scdepth-unpaired", "report@table1", "report@table2", "report@table3",
                    "figures"} <= expected
        ran = dry_run(proj, "--force-downstream")
        assert ran == expected, (sorted(ran - expected), sorted(expected - ran))
        assert not ran & {f"{stage}@{a}" for a in no_ppnet for stage in ("finetune", "evaluate")}
    finally:
        params_path.write_text(original)
    assert changed_stages(proj) == set()


def test_experiments_carry_their_metrics(smoke):
    """`dvc exp show` / `dvc metrics diff` compare an experiment with its baseline commit, numbers included, and
    `dvc plots diff` renders both revisions' trajectories."""
    proj, _, _, _ = smoke
    sh(["git", "add", "-A"], proj)
    sh(["git", "commit", "-qm", "baseline results", "--allow-empty"], proj)
    tracked = sh(["git", "ls-files", "metrics", "plots"], proj).stdout.split()
    assert "metrics/eval/monodepth2-unpaired.json" in tracked
    assert "plots/eval/monodepth2-unpaired/trajectory_09.csv" in tracked
    base = json.loads((proj / "metrics/eval/monodepth2-unpaired.json").read_text())
    # threshold 0.9 is the change the README shows; on the smoke profile no PPnet confidence passes any threshold
    # (2 training epochs: measured 0.000), so c = 1 (use_uncertainty false) is set too, which lets labels pass
    sh([sys.executable, "-m", "dvc", "exp", "run", "-n", "unpaired-thr09",
        "-S", "ablations.monodepth2-unpaired.threshold=0.9",
        "-S", "+ablations.monodepth2-unpaired.use_uncertainty=false"], proj)
    new = json.loads((proj / "metrics/eval/monodepth2-unpaired.json").read_text())
    assert new["sequences"]["09"]["ate_m"] != base["sequences"]["09"]["ate_m"]

    import csv
    import io

    show = sh([sys.executable, "-m", "dvc", "exp", "show", "--no-pager", "--csv"], proj).stdout
    rows = list(csv.DictReader(io.StringIO(show)))
    col = "metrics/eval/monodepth2-unpaired.json:sequences.09.ate_m"
    assert col in rows[0], sorted(k for k in rows[0] if "monodepth2-unpaired" in k)[:20]
    by_name = {r["Experiment"] or r["rev"]: r for r in rows}
    assert float(by_name["workspace"][col]) == pytest.approx(new["sequences"]["09"]["ate_m"], rel=1e-5)
    assert float(by_name["unpaired-thr09"][col]) == pytest.approx(new["sequences"]["09"]["ate_m"], rel=1e-5)
    baseline_row = next(r for r in rows if r["rev"] not in ("workspace",) and r["Experiment"] in ("", None))
    assert float(baseline_row[col]) == pytest.approx(base["sequences"]["09"]["ate_m"], rel=1e-5)

    diff = json.loads(sh([sys.executable, "-m", "dvc", "metrics", "diff", "--json", "HEAD", "unpaired-thr09"],
                         proj).stdout)
    d = diff["metrics/eval/monodepth2-unpaired.json"]["sequences.09.ate_m"]
    assert d["old"] == pytest.approx(base["sequences"]["09"]["ate_m"]) and d["new"] == pytest.approx(
        new["sequences"]["09"]["ate_m"]) and d["diff"] != 0
    untouched = "metrics/eval/scdepth-unpaired.json"
    assert untouched not in diff or all(v.get("diff") in (0, None) for v in diff[untouched].values())

    plots = json.loads(sh([sys.executable, "-m", "dvc", "plots", "diff", "HEAD", "unpaired-thr09", "--json",
                           "--targets", "eval/monodepth2-unpaired/trajectories"], proj).stdout)
    (plot,) = plots["data"]["eval/monodepth2-unpaired/trajectories"]
    assert plot["revisions"] == ["HEAD", "unpaired-thr09"]
    values = plot["content"]["data"]["values"]
    pred = {rev: [(v["filename"], v["frame"], v["x"], v["z"]) for v in values if v["rev"] == rev and v["source"] == "pred"]
            for rev in plot["revisions"]}
    assert {f for f, *_ in pred["HEAD"]} == {"trajectory_09.csv", "trajectory_10.csv"}
    assert len(pred["HEAD"]) == len(pred["unpaired-thr09"]) > 0 and pred["HEAD"] != pred["unpaired-thr09"]
    sh(["git", "checkout", "-q", "--", "."], proj)           # back to the baseline commit's results
    sh([sys.executable, "-m", "dvc", "checkout", "-q"], proj)
    # reports/ (git-ignored, not cached) is all that is left to rebuild
    ran = set(re.findall(r"Running stage '([^']+)'", sh([sys.executable, "-m", "dvc", "repro"], proj).stdout))
    assert ran <= {"report@table1", "report@table3", "figures"}, ran
    assert changed_stages(proj) == set()
