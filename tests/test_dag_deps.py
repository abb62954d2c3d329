"""Every dvc.yaml stage's code deps are complete and minimal: they cover the import closure of the stage's script
inside src/motionhint (computed from the code, tests/dag_closure.py), and every code dep is in that closure.
Otherwise an edit to, say, the pose maths would rerun nothing downstream and `dvc status` would say all is well.
"""

from __future__ import annotations

import ast
import copy

import pytest

from dag_closure import (EXEMPT, NOT_EXEMPT_FOR, ROOT, check_code_deps, closure, data_dep_problems, load_dvc,
                         stage_bodies, stage_script)

DVC = load_dvc()


@pytest.mark.parametrize("stage", sorted(stage_bodies(DVC)))
def test_code_deps_are_the_import_closure(stage):
    assert check_code_deps(stage, stage_bodies(DVC)[stage]) == []


def test_the_check_finds_a_missing_and_a_needless_dep():
    body = copy.deepcopy(stage_bodies(DVC)["evaluate"])
    body["deps"].remove("src/motionhint/geometry.py")
    body["deps"].append("src/motionhint/ppnet/model.py")
    problems = check_code_deps("evaluate", body)
    assert "evaluate: stages/evaluate.py imports src/motionhint/geometry.py, which is not a dep" in problems
    assert ("evaluate: dep src/motionhint/ppnet/model.py is not imported by stages/evaluate.py (needless reruns)"
            in problems)
    body = copy.deepcopy(stage_bodies(DVC)["synthesize"])
    body["deps"].append("src/motionhint/synthetic")
    assert any("synthetic/ holds modules the stage never imports: src/motionhint/synthetic/motion_stats.py" in p
               for p in check_code_deps("synthesize", body))


def test_the_data_check_finds_an_undeclared_read_and_an_unread_dep():
    produced = ["/p/data/synthetic", "/p/models/fill/a", "/p/models/finetune/a"]
    own = ["/p/models/finetune/a"]
    reads = {"/p/data/synthetic/sequences/09/image_2", "/p/models/fill/a/fill.json",
             "/p/models/finetune/a/history.json",          # its own output (a resumed run reads it): not a dep
             "/p/models/.resume/x/state.pt",               # no stage's output: not a DVC dep
             "/usr/lib/python3.11/os.py"}
    assert data_dep_problems("s", ["/p/data/synthetic", "/p/models/fill/a"], own, produced, reads) == []
    assert data_dep_problems("s", ["/p/data/synthetic"], own, produced, reads) == [
        "s: reads /p/models/fill/a/fill.json, which no dep covers"]
    assert data_dep_problems("s", ["/p/data/synthetic", "/p/models/fill/a", "/p/metrics/x.json"], own, produced,
                             reads) == ["s: dep /p/metrics/x.json is never read (needless reruns)"]


def test_closure_follows_lazy_and_relative_imports():
    # stages/pretrain.py imports the library inside run(); ssmvo.systems imports its siblings relatively or not
    mods = closure(ROOT / "stages" / "pretrain.py", set(EXEMPT))
    assert {"src/motionhint/ssmvo/trainer.py", "src/motionhint/ssmvo/networks.py", "src/motionhint/ssmvo/layers.py",
            "src/motionhint/geometry.py", "src/motionhint/ssmvo/__init__.py"} <= mods
    assert not [m for m in mods if m.startswith("src/motionhint/ppnet/")]


def test_fill_and_finetune_read_only_the_model_labels_and_checkpoints_of_ppnet():
    """A change to PPnet's training, evaluation or figure code reruns the ppnet stage, not every fill and fine-tune."""
    base = "src/motionhint/ppnet/"
    ppnet_mods = {s: {m for m in closure(ROOT / "stages" / f"{s}.py", set(EXEMPT)) if m.startswith(base)}
                  for s in ("fill", "finetune", "ppnet")}
    assert ppnet_mods["fill"] == set()
    assert ppnet_mods["finetune"] == {base + "__init__.py", base + "model.py", base + "labels.py",
                                      base + "checkpoints.py"}
    assert ppnet_mods["ppnet"] == {str(f.relative_to(ROOT)) for f in (ROOT / base).glob("*.py")}
    assert "src/motionhint/plots.py" not in closure(ROOT / "stages" / "finetune.py", set(EXEMPT))


def test_fill_reads_none_of_the_motion_loss():
    """The Pose Manager fill runs the pre-trained system only: a change to the labels, the motion loss, MLRA, the
    diagnostics or the trainer reruns the fine-tunes, not the fills."""
    fill = closure(ROOT / "stages" / "fill.py", set(EXEMPT))
    assert {m for m in fill if m.startswith("src/motionhint/finetune/")} == {
        f"src/motionhint/finetune/{m}.py" for m in ("__init__", "fill", "pose_manager", "vectors")}
    assert "src/motionhint/ssmvo/trainer.py" not in fill


def test_exemptions_hold():
    for rel, reason in EXEMPT.items():
        assert (ROOT / rel).is_file(), rel
        assert reason
        if rel.endswith("__init__.py"):       # docstring and constant assignments only: nothing to run
            tree = ast.parse((ROOT / rel).read_text())
            for node in tree.body:
                ok = (isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant)) or (
                    isinstance(node, ast.Assign) and isinstance(node.value, ast.Constant))
                assert ok, f"{rel}:{node.lineno}: more than a docstring or a constant; remove the exemption"
    # errors.py defines exception classes and imports nothing of the package
    tree = ast.parse((ROOT / "src/motionhint/errors.py").read_text())
    assert not [n for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and (n.module or "").startswith("motionhint")]
    for stage, mods in NOT_EXEMPT_FOR.items():
        assert stage in DVC["stages"] and set(mods) <= set(EXEMPT)


def test_every_stage_names_one_script():
    scripts = {stage_script(b) for b in stage_bodies(DVC).values()}
    assert scripts == {f"stages/{p.name}" for p in (ROOT / "stages").glob("[!_]*.py")}


def test_bytecode_caches_do_not_change_code_deps(tmp_path):
    """A folder dep (src/motionhint/ssmvo) hashes the same once Python has written __pycache__/ into it."""
    from dvc.repo import Repo

    with Repo(str(ROOT)) as repo:
        for name in ("src/motionhint/ssmvo/__pycache__/x.cpython-311.pyc", "src/motionhint/x.pyc"):
            assert repo.dvcignore.is_ignored_file(str(ROOT / name)) or repo.dvcignore.is_ignored(
                repo.fs, str(ROOT / name)), name
