"""MLflow tracking for every stage: one store, one experiment, a parent run per pipeline run, a run per stage.

- The store is ``MLFLOW_TRACKING_URI`` when set, else ``params.yaml: tracking.uri`` when not empty, else
  ``sqlite:///<project root>/mlflow.db``. The project root is ``DVC_ROOT`` when DVC runs the stage (queued and
  temporary experiments run in ``.dvc/tmp/exps/...`` but still log to the project's store), else the folder
  holding ``dvc.yaml`` above the working directory.
- Artifacts go to ``<project root>/mlartifacts`` (set explicitly on the experiment, never a cwd-relative default).
- The parent run of a pipeline run is named by ``DVC_EXP_NAME`` under ``dvc exp run``, else by the git revision
  plus the hash of params.yaml; every stage run is nested under it and tagged with the stage, system, setup,
  ablation, git commit and the hash of the stage's params.
- Tracking is never fatal: when the store is unreachable or locked, a warning is printed once and the stage goes on
  (its outputs are the DVC outputs; MLflow is the place to compare them).
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import io
import json
import os
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path
from typing import Any, Iterator

from motionhint.config import flatten, params_hash

TAG_PREFIX = "motionhint."
_MAX_PARAM_LEN = 6000


def project_root(start: str | Path | None = None) -> Path:
    """``DVC_ROOT`` when set, else the nearest folder above ``start`` (cwd) holding dvc.yaml, else cwd."""
    env = os.environ.get("DVC_ROOT")
    if env:
        return Path(env).resolve()
    here = Path(start or os.getcwd()).resolve()
    for p in (here, *here.parents):
        if (p / "dvc.yaml").exists() or (p / ".dvc").is_dir():
            return p
    return here


def tracking_uri(params: dict[str, Any] | None = None, root: Path | None = None) -> str:
    env = os.environ.get("MLFLOW_TRACKING_URI")
    if env:
        return env
    uri = ((params or {}).get("tracking") or {}).get("uri") or ""
    if uri:
        return uri
    root = root or project_root()
    return f"sqlite:///{root / 'mlflow.db'}"


def experiment_name(params: dict[str, Any] | None = None) -> str:
    return os.environ.get("MLFLOW_EXPERIMENT_NAME") or ((params or {}).get("tracking") or {}).get(
        "experiment") or "motionhint"


def _git(root: Path, *args: str) -> str:
    try:
        out = subprocess.run(["git", *args], cwd=root, capture_output=True, text=True, timeout=10)
        return out.stdout.strip() if out.returncode == 0 else ""
    except (OSError, subprocess.SubprocessError):
        return ""


def git_commit(root: Path | None = None) -> str:
    return _git(root or project_root(), "rev-parse", "HEAD") or "unknown"


def pipeline_id(root: Path | None = None) -> str:
    """The parent run's name: ``DVC_EXP_NAME``, else ``<git short rev>-<params.yaml hash>``."""
    name = os.environ.get("DVC_EXP_NAME")
    if name:
        return name
    root = root or project_root()
    rev = (git_commit(root) or "unknown")[:8]
    p = root / "params.yaml"
    h = hashlib.sha256(p.read_bytes()).hexdigest()[:8] if p.exists() else "noparams"
    return f"{rev}-{h}"


@contextlib.contextmanager
def _file_lock(path: Path) -> Iterator[None]:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a+") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def _quiet_env() -> None:
    # fail fast against an unreachable server instead of retrying for minutes
    os.environ.setdefault("MLFLOW_HTTP_REQUEST_MAX_RETRIES", "0")
    os.environ.setdefault("MLFLOW_HTTP_REQUEST_TIMEOUT", "10")
    os.environ.setdefault("GIT_PYTHON_REFRESH", "quiet")
    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
    # no usage telemetry: this machine may have no network, and its background thread must not be running
    # when a stage forks worker processes (a forked child can inherit a lock that thread holds)
    os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
    os.environ.setdefault("DO_NOT_TRACK", "true")


def init_store(uri: str | None = None, experiment: str | None = None, root: Path | None = None) -> str:
    """Create or upgrade the store once (under a file lock) and make sure the experiment exists.

    Returns the experiment id. Several processes migrating a fresh SQLite database at once race, so the first
    caller does it under ``<root>/.dvc/tmp/mlflow.lock`` (or a temp-dir lock) and the others wait.
    """
    _quiet_env()
    from mlflow.tracking import MlflowClient

    root = root or project_root()
    uri = uri or tracking_uri(root=root)
    experiment = experiment or experiment_name()
    lock = (root / ".dvc" / "tmp" / "mlflow.lock") if (root / ".dvc").is_dir() else \
        Path(tempfile.gettempdir()) / f"motionhint-mlflow-{hashlib.sha1(uri.encode()).hexdigest()[:8]}.lock"
    with _file_lock(lock):
        client = MlflowClient(tracking_uri=uri)
        exp = client.get_experiment_by_name(experiment)
        if exp is not None:
            return exp.experiment_id
        artifacts = None
        if uri.startswith("sqlite:") or uri.startswith("file:") or "://" not in uri:
            artifacts = (root / "mlartifacts").resolve().as_uri()
        return client.create_experiment(experiment, artifact_location=artifacts)


class StageRun:
    """A handle on one stage's MLflow run; every method is a safe no-op when tracking is off or broken."""

    def __init__(self, client: Any = None, run_id: str | None = None, stage: str = "", uri: str = ""):
        self.client = client
        self.run_id = run_id
        self.stage = stage
        self.uri = uri
        self._warned = False

    @property
    def active(self) -> bool:
        return self.client is not None and self.run_id is not None

    def _call(self, method: str, *args: Any, **kwargs: Any) -> Any:
        """Call ``self.client.<method>``; a failure warns once and returns None."""
        if not self.active:
            return None
        what = method
        try:
            return getattr(self.client, method)(*args, **kwargs)
        except Exception as e:  # tracking must never lose training
            if not self._warned:
                warn(f"MLflow {what} failed ({type(e).__name__}: {str(e)[:200]}); the stage goes on without it")
                self._warned = True
            return None

    def log_params(self, params: dict[str, Any]) -> None:
        if not self.active:
            return
        from mlflow.entities import Param

        flat = flatten(params)
        items = [Param(k[:250], str(v)[:_MAX_PARAM_LEN]) for k, v in sorted(flat.items())]
        for i in range(0, len(items), 100):
            self._call("log_batch", self.run_id, params=items[i:i + 100])

    def log_metrics(self, metrics: dict[str, Any], step: int | None = None) -> None:
        if not self.active:
            return
        from mlflow.entities import Metric

        now = int(time.time() * 1000)
        items = []
        for k, v in flatten(metrics).items():
            try:
                fv = float(v)
            except (TypeError, ValueError):
                continue
            if fv != fv or fv in (float("inf"), float("-inf")):
                continue
            items.append(Metric(k[:250], fv, now, int(step or 0)))
        for i in range(0, len(items), 500):
            self._call("log_batch", self.run_id, metrics=items[i:i + 500])

    def set_tags(self, tags: dict[str, Any]) -> None:
        for k, v in tags.items():
            if v is not None:
                self._call("set_tag", self.run_id, k, str(v))

    def log_artifact(self, path: str | Path, artifact_path: str | None = None) -> None:
        path = Path(path)
        if not path.exists():
            return
        if path.is_dir():
            self._call("log_artifacts", self.run_id, str(path), artifact_path)
        else:
            self._call("log_artifact", self.run_id, str(path), artifact_path)

    def log_dict(self, obj: Any, name: str) -> None:
        self._call("log_dict", self.run_id, obj, name)

    def log_figure(self, fig: Any, name: str) -> None:
        self._call("log_figure", self.run_id, fig, name)

    def log_image(self, image: Any, name: str, step: int | None = None) -> None:
        import numpy as np

        arr = np.asarray(image)
        if arr.dtype != np.uint8:
            arr = np.clip(arr * (255.0 if arr.max() <= 1.0 else 1.0), 0, 255).astype(np.uint8)
        key = name if step is None else f"{Path(name).stem}_{int(step):07d}{Path(name).suffix or '.png'}"
        if not Path(key).suffix:
            key += ".png"
        self._call("log_image", self.run_id, arr, key)


def warn(message: str) -> None:
    print(f"warning: {message}", file=sys.stderr)


def _find_or_create_parent(client: Any, exp_id: str, pid: str, root: Path) -> str:
    from mlflow.entities import ViewType

    runs = client.search_runs([exp_id], filter_string=f"tags.`{TAG_PREFIX}pipeline_id` = '{pid}' and "
                                                      f"tags.`{TAG_PREFIX}kind` = 'pipeline'",
                              run_view_type=ViewType.ACTIVE_ONLY, max_results=1)
    if runs:
        return runs[0].info.run_id
    run = client.create_run(exp_id, run_name=pid, tags={
        f"{TAG_PREFIX}kind": "pipeline", f"{TAG_PREFIX}pipeline_id": pid,
        f"{TAG_PREFIX}git_commit": git_commit(root),
        "mlflow.source.name": "dvc repro",
    })
    return run.info.run_id


@contextlib.contextmanager
def stage_run(stage: str, params: Any = None, tags: dict[str, Any] | None = None,
              run_name: str | None = None, all_params: dict[str, Any] | None = None) -> Iterator[StageRun]:
    """Open a nested MLflow run for one stage under the pipeline's parent run.

    ``params`` is the stage's params section (a dict or dataclass); it is logged flattened and hashed into the
    ``motionhint.params_hash`` tag. ``tags`` adds e.g. system / setup / ablation. The run ends FINISHED, or FAILED
    when the block raises (the exception propagates). Tracking problems only warn.
    """
    _quiet_env()
    from motionhint.config import to_dict

    root = project_root()
    section = to_dict(params) if params is not None else {}
    handle = StageRun(stage=stage)
    if os.environ.get("MOTIONHINT_TRACKING", "1") in ("0", "off", "false"):
        yield handle
        return
    try:
        from mlflow.tracking import MlflowClient

        uri = tracking_uri(all_params, root)
        exp_id = init_store(uri, experiment_name(all_params), root)
        client = MlflowClient(tracking_uri=uri)
        pid = pipeline_id(root)
        with _file_lock((root / ".dvc" / "tmp" / "mlflow-parent.lock") if (root / ".dvc").is_dir()
                        else Path(tempfile.gettempdir()) / "motionhint-mlflow-parent.lock"):
            parent = _find_or_create_parent(client, exp_id, pid, root)
        name = run_name or os.environ.get("DVC_STAGE") or stage
        all_tags = {
            "mlflow.parentRunId": parent,
            f"{TAG_PREFIX}kind": "stage",
            f"{TAG_PREFIX}stage": stage,
            f"{TAG_PREFIX}dvc_stage": os.environ.get("DVC_STAGE", name),
            f"{TAG_PREFIX}pipeline_id": pid,
            f"{TAG_PREFIX}git_commit": git_commit(root),
            f"{TAG_PREFIX}params_hash": params_hash(section),
        }
        for k, v in (tags or {}).items():
            if v is not None:
                all_tags[k if "." in k else f"{TAG_PREFIX}{k}"] = str(v)
        run = client.create_run(exp_id, run_name=name, tags=all_tags)
        handle = StageRun(client, run.info.run_id, stage, uri)
        if section:
            handle.log_params(section if isinstance(section, dict) else {"value": section})
    except Exception as e:
        warn(f"MLflow tracking unavailable ({type(e).__name__}: {str(e)[:200]}); "
             f"stage '{stage}' runs without it")
        handle = StageRun(stage=stage)
    status = "FINISHED"
    try:
        yield handle
    except BaseException:
        status = "FAILED"
        raise
    finally:
        if handle.active:
            handle._call("set_terminated", handle.run_id, status)
            # the parent's end time follows its latest stage (a pipeline run has no other "end")
            parent = handle._call("get_run", handle.run_id)
            if parent is not None:
                pid = parent.data.tags.get("mlflow.parentRunId")
                if pid:
                    handle._call("set_terminated", pid, "FINISHED")


def stage_runs(uri: str, experiment: str = "motionhint") -> list[dict[str, Any]]:
    """All stage runs of the experiment as plain dicts (name, tags, metrics, params) — for tests and reports."""
    from mlflow.tracking import MlflowClient

    client = MlflowClient(tracking_uri=uri)
    exp = client.get_experiment_by_name(experiment)
    if exp is None:
        return []
    out = []
    for r in client.search_runs([exp.experiment_id], max_results=5000):
        out.append({"run_id": r.info.run_id, "name": r.info.run_name, "status": r.info.status,
                    "tags": dict(r.data.tags), "metrics": dict(r.data.metrics), "params": dict(r.data.params)})
    return out
