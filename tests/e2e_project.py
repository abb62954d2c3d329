"""The smoke-profile project copies the end-to-end tests work in, and the reference run they share.

``make_copy`` puts this tree's files into a fresh git repository on the smoke profile; ``sh`` runs a command in
it with a clean environment. The first full ``dvc repro`` of a test session (tests/test_e2e.py's fixture)
publishes its metrics and reports as the session's reference (``publish_reference``) in a folder that every
pytest-xdist worker of the session sees; tests/test_e2e_repro.py compares a second run from scratch with it,
waiting for it while it is being made (a file lock) or making it when no other test has (that file run alone).
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Iterator

ROOT = Path(__file__).resolve().parents[1]


def env_for(extra=None):
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}:{os.environ.get('PATH', '')}",
           "GIT_AUTHOR_NAME": "t", "GIT_AUTHOR_EMAIL": "t@example.com", "GIT_COMMITTER_NAME": "t",
           "GIT_COMMITTER_EMAIL": "t@example.com", "PYTHONHASHSEED": "0"}
    env.pop("DVC_ROOT", None)
    env.pop("MLFLOW_TRACKING_URI", None)
    env.update(extra or {})
    return env


def sh(cmd, cwd, env=None, check=True, timeout=1800):
    r = subprocess.run(cmd, cwd=cwd, env=env or env_for(), capture_output=True, text=True, timeout=timeout,
                       shell=isinstance(cmd, str))
    if check and r.returncode != 0:
        raise AssertionError(f"{cmd} failed ({r.returncode}):\nSTDOUT:\n{r.stdout[-6000:]}\nSTDERR:\n{r.stderr[-6000:]}")
    return r


def make_copy(dest: Path) -> Path:
    files = subprocess.run(["git", "ls-files", "-co", "--exclude-standard"], cwd=ROOT, capture_output=True,
                           text=True, check=True).stdout.split("\n")
    for f in filter(None, files):
        src = ROOT / f
        if src.is_file():
            (dest / f).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / f)
    sh(["git", "init", "-q"], dest)
    sh([sys.executable, "-m", "motionhint", "profile", "smoke"], dest)
    sh(["git", "add", "-A"], dest)
    sh(["git", "commit", "-qm", "smoke copy"], dest)
    return dest


def stage_names(cwd: Path) -> list[str]:
    out = sh([sys.executable, "-m", "dvc", "stage", "list", "--names-only"], cwd).stdout
    return [line.strip() for line in out.splitlines() if line.strip()]


def changed_stages(cwd: Path) -> set[str]:
    out = sh([sys.executable, "-m", "dvc", "status", "--json"], cwd).stdout
    return set(json.loads(out or "{}"))


def _session_root(tmp_path_factory) -> Path:
    """A folder of this test session that all its pytest-xdist workers share (each has its own basetemp below)."""
    base = tmp_path_factory.getbasetemp()
    return base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base


@contextlib.contextmanager
def reference_lock(tmp_path_factory) -> Iterator[Path]:
    """Hold the session's reference lock; yields the reference folder (complete once ``complete`` exists in it)."""
    root = _session_root(tmp_path_factory)
    with open(root / "smoke-reference.lock", "a+") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield root / "smoke-reference"
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def publish_reference(ref: Path, proj: Path) -> Path:
    """Copy the results of a complete run in ``proj`` (metrics, reports) to ``ref``, unless it already holds
    some; call it holding :func:`reference_lock`."""
    if not (ref / "complete").exists():
        tmp = ref.with_name(ref.name + ".tmp")
        shutil.rmtree(tmp, ignore_errors=True)
        shutil.copytree(proj / "metrics", tmp / "metrics")
        shutil.copytree(proj / "reports", tmp / "reports")
        (tmp / "complete").write_text(str(proj))
        shutil.rmtree(ref, ignore_errors=True)
        tmp.rename(ref)
    return ref


def reference_run(tmp_path_factory) -> Path:
    """The session's reference results: those tests/test_e2e.py's fixture published (waiting while its run holds
    the lock), else those of a plain ``dvc repro`` from scratch made here, tracking off."""
    with reference_lock(tmp_path_factory) as ref:
        if not (ref / "complete").exists():
            proj = make_copy(tmp_path_factory.mktemp("e2e-reference") / "proj")
            sh([sys.executable, "-m", "dvc", "repro"], proj, env=env_for({"MOTIONHINT_TRACKING": "0"}))
            publish_reference(ref, proj)
        return ref


def drop_timings(d):
    """Wall-clock figures (seconds, samples/s) are measurements of the machine, not results."""
    if isinstance(d, dict):
        for k in list(d):
            if any(t in k for t in ("time", "seconds", "per_s", "throughput", "fps")):
                del d[k]
            else:
                drop_timings(d[k])
    elif isinstance(d, list):
        for v in d:
            drop_timings(v)
