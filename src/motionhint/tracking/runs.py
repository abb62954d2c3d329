"""MLflow tracking for every stage: one store, one experiment, a parent run per pipeline run, a run per stage.

- The store is ``MLFLOW_TRACKING_URI`` when set, else ``params.yaml: tracking.uri`` when not empty, else
  ``sqlite:///<project root>/mlflow.db``. The project root is ``DVC_ROOT`` when DVC runs the stage (queued and
  temporary experiments run in ``.dvc/tmp/exps/...`` but still log to the project's store), else the folder
  holding ``dvc.yaml`` above the working directory.
- Artifacts go to ``<project root>/mlartifacts`` (set explicitly on the experiment, never a cwd-relative default).
- The parent run of a pipeline run is named by ``DVC_EXP_NAME`` under ``dvc exp run``, else by the git revision
  plus the hash of params.yaml; every stage run is nested under it and tagged with the stage, system, setup,
  ablation, git commit and the hash of the stage's params.
- MLflow's own tags on every run: ``mlflow.runName``, ``mlflow.source.name`` (the stage script, relative to the
  project root; ``dvc repro`` for the parent), ``mlflow.source.type`` (LOCAL), ``mlflow.source.git.commit``,
  ``mlflow.user``, and ``mlflow.parentRunId`` on the stage runs.
- Status: a stage run ends FINISHED, FAILED when its block raises, KILLED on SIGINT / SIGTERM (a trainer that
  stopped on a signal, a KeyboardInterrupt, or SIGTERM outside training, which :func:`stage_run` turns into
  :class:`StageKilled`, exit code 143, so that atomic outputs are cleaned up). The parent is RUNNING while one of
  its stages runs and then takes the status of its latest stage.
- Data: ``stage_run(..., dataset=root)`` records the dataset root with ``log_input`` (an MLflow dataset named by
  the root, its digest the DVC hash of the folder, :func:`dvc_hash`, the value ``dvc.lock`` lists for it), so the
  UI's dataset column says which data a run saw. :meth:`StageRun.tag_output` tags a model folder with its path
  and DVC hash, computed the way DVC hashes an output once the command has exited, so a run leads to the
  ``dvc.lock`` entry of the exact files (the models themselves stay in DVC's cache, not in MLflow).
- Metric names use one separator, ``/`` (MLflow's UI groups charts by it): nested dicts are flattened with it and
  a ``.`` in a name becomes ``/``. Metrics are sent in batches (``log_batch``, at most 1000 a request) every
  10 s, when 1000 are pending, and when the run ends; images with a step go through ``log_image(key, step)``
  (the UI's image slider).
- Clients (:mod:`motionhint.tracking.clients`): a stage talks to an ``http(s)://`` server through MLflow's REST
  API without importing MLflow (3-5 CPU-s less a stage), and to every other store through MLflow's own client.
  ``motionhint repro`` starts such a server on 127.0.0.1 for the project's SQLite store while it runs
  (:mod:`motionhint.tracking.server`), so its stages start as fast as with tracking off but for DVC.
- Tracking is never fatal: when the store is unreachable or locked, a warning is printed once and the stage goes on
  (its outputs are the DVC outputs; MLflow is the place to compare them).
"""

from __future__ import annotations

import contextlib
import fcntl
import getpass
import hashlib
import json
import logging
import os
import signal
import subprocess
import threading
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Iterator

from motionhint.config import flatten, params_hash

logger = logging.getLogger(__name__)

TAG_PREFIX = "motionhint."
METRIC_SEP = "/"
_MAX_PARAM_LEN = 6000
_BATCH = 1000              # MLflow's limit of metrics per log_batch request
_FLUSH_SECONDS = 10.0


class StageKilled(SystemExit):
    """SIGTERM outside training: unwinds the stage (atomic outputs are removed), the run ends KILLED, exit 143."""

    def __init__(self, signum: int = int(signal.SIGTERM)):
        super().__init__(128 + int(signum))
        self.signum = int(signum)


def metric_name(key: str) -> str:
    """The one metric-name separator: ``09.t_err_pct`` -> ``09/t_err_pct``."""
    return str(key).replace(".", METRIC_SEP)[:250]


def _killed(exc: BaseException) -> bool:
    """An exception that means the process was told to stop (the run ends KILLED rather than FAILED)."""
    return isinstance(exc, (KeyboardInterrupt, StageKilled)) or getattr(exc, "signum", None) is not None


# --------------------------------------------------------------------------------------------------------------
# DVC's hashes
# --------------------------------------------------------------------------------------------------------------

_IGNORED_DIRS = {".git", ".hg", ".dvc"}          # DVC never walks these


def _file_md5(path: Path) -> str:
    h = hashlib.md5()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


class HashCache:
    """File md5s remembered by (inode, size, mtime in ns), as DVC's own state database does, in one JSON file.

    A stage that records its dataset (:meth:`StageRun.log_dataset`) would otherwise read every byte of it again
    (the default benchmark: hundreds of MB, in each of ~45 stages). A file whose inode, size or modification time
    changed is hashed again; entries of files that are gone are dropped when the cache is saved. Several stages
    running at once may each save: the file is replaced whole (atomically), and a lost entry is only hashed again.
    """

    def __init__(self, path: Path | None):
        self.path = path
        self.entries: dict[str, list] = {}
        self.changed = False
        if path is not None and path.is_file():
            with contextlib.suppress(OSError, ValueError):
                data = json.loads(path.read_text(encoding="utf-8"))
                if isinstance(data, dict) and data.get("version") == 1:
                    self.entries = dict(data.get("files") or {})

    def md5(self, f: Path, st: os.stat_result) -> str:
        key = str(f)
        stamp = [st.st_ino, st.st_size, st.st_mtime_ns]
        hit = self.entries.get(key)
        if hit is not None and hit[:3] == stamp:
            return hit[3]
        digest = _file_md5(f)
        self.entries[key] = [*stamp, digest]
        self.changed = True
        return digest

    def save(self) -> None:
        if self.path is None or not self.changed:
            return
        live = {k: v for k, v in self.entries.items() if os.path.exists(k)}
        with contextlib.suppress(OSError):
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(prefix=".hashes.", dir=self.path.parent)
            with os.fdopen(fd, "w", encoding="utf-8") as fh:
                json.dump({"version": 1, "files": live}, fh)
            os.replace(tmp, self.path)


def hash_cache_path(root: Path | None = None) -> Path | None:
    """Where a project keeps its :class:`HashCache` (``.dvc/tmp/motionhint-hashes.json``; None outside DVC)."""
    root = root or project_root()
    return root / ".dvc" / "tmp" / "motionhint-hashes.json" if (root / ".dvc").is_dir() else None


def dvc_hash(path: str | Path, cache: HashCache | None = None) -> dict[str, Any]:
    """The hash DVC 3 records for ``path`` in dvc.lock (``md5``), with its ``size`` and (folders) ``nfiles``.

    A file: the md5 of its bytes. A folder: the md5 of DVC's manifest, the JSON list (sorted by ``relpath``,
    keys sorted) of ``{"md5": <file md5>, "relpath": <posix path>}`` of every file below it, plus ``.dir``.
    Files listed in a ``.dvcignore`` are not left out here (the project has none). Reads every byte once, or
    (with ``cache``) only the files that changed since the cache saw them.
    """
    path = Path(path)
    if path.is_file():
        return {"md5": _file_md5(path), "size": path.stat().st_size}
    if not path.is_dir():
        raise FileNotFoundError(f"{path}: no such file or folder")
    entries, size = [], 0
    base = path.resolve()
    for dirpath, dirnames, filenames in os.walk(path, followlinks=True):
        dirnames[:] = [d for d in dirnames if d not in _IGNORED_DIRS]
        for name in filenames:
            f = Path(dirpath) / name
            st = f.stat()
            digest = cache.md5(base / f.relative_to(path), st) if cache is not None else _file_md5(f)
            entries.append({"md5": digest, "relpath": f.relative_to(path).as_posix()})
            size += st.st_size
    entries.sort(key=lambda e: e["relpath"])
    manifest = json.dumps(entries, sort_keys=True).encode("utf-8")
    return {"md5": hashlib.md5(manifest).hexdigest() + ".dir", "size": size, "nfiles": len(entries)}


def script_name(root: Path | None = None) -> str:
    """The running script relative to the project root (``stages/finetune.py``), for ``mlflow.source.name``."""
    argv0 = sys.argv[0] if sys.argv and sys.argv[0] else ""
    if not argv0 or argv0 in ("-c", "-"):
        return "python"
    p = Path(argv0).resolve()
    try:
        return p.relative_to((root or project_root()).resolve()).as_posix()
    except ValueError:
        return p.name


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
    from motionhint.tracking.clients import open_client

    root = root or project_root()
    uri = uri or tracking_uri(root=root)
    experiment = experiment or experiment_name()
    lock = (root / ".dvc" / "tmp" / "mlflow.lock") if (root / ".dvc").is_dir() else \
        Path(tempfile.gettempdir()) / f"motionhint-mlflow-{hashlib.sha1(uri.encode()).hexdigest()[:8]}.lock"
    with _file_lock(lock):
        client = open_client(uri)
        exp_id = client.experiment_id(experiment)
        if exp_id is not None:
            return exp_id
        artifacts = None
        if uri.startswith("sqlite:") or uri.startswith("file:") or "://" not in uri:
            artifacts = (root / "mlartifacts").resolve().as_uri()
        return client.create_experiment(experiment, artifact_location=artifacts)


class StageRun:
    """A handle on one stage's MLflow run; every method is a safe no-op when tracking is off or broken."""

    def __init__(self, client: Any = None, run_id: str | None = None, stage: str = "", uri: str = "",
                 root: Path | None = None):
        self.client = client
        self.run_id = run_id
        self.stage = stage
        self.uri = uri
        self.root = root
        self._warned = False
        self._pending: list[Any] = []
        self._last_flush = time.monotonic()
        self.parent_id: str | None = None     # the pipeline's parent run (set by stage_run)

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
                logger.warning(f"warning: MLflow {what} failed ({type(e).__name__}: {str(e)[:200]}); "
                               "the stage goes on without it")
                self._warned = True
            return None

    def parent(self) -> "StageRun":
        """A handle on the pipeline's parent run (what a stage records for the whole pipeline run, e.g. the
        verdict table); inactive, so that every call is a no-op, where tracking is off or there is no parent."""
        if not self.active or self.parent_id is None:
            return StageRun(stage=self.stage)
        return StageRun(self.client, self.parent_id, self.stage, self.uri, self.root)

    def log_params(self, params: dict[str, Any]) -> None:
        if not self.active:
            return
        flat = flatten(params)
        items = [(k[:250], str(v)[:_MAX_PARAM_LEN]) for k, v in sorted(flat.items())]
        for i in range(0, len(items), 100):
            self._call("log_batch", self.run_id, params=items[i:i + 100])

    def log_metrics(self, metrics: dict[str, Any], step: int | None = None) -> None:
        """Queue ``metrics`` (nested dicts flattened, names with ``/``) at ``step``; sent in batches."""
        if not self.active:
            return
        now = int(time.time() * 1000)
        for k, v in flatten(metrics).items():
            try:
                fv = float(v)
            except (TypeError, ValueError):
                continue
            if fv != fv or fv in (float("inf"), float("-inf")):
                continue
            self._pending.append((metric_name(k), fv, now, int(step or 0)))
        if len(self._pending) >= _BATCH or time.monotonic() - self._last_flush >= _FLUSH_SECONDS:
            self.flush()

    def flush(self) -> None:
        """Send the queued metrics (``log_batch``, at most 1000 a request)."""
        pending, self._pending = self._pending, []
        self._last_flush = time.monotonic()
        for i in range(0, len(pending), _BATCH):
            self._call("log_batch", self.run_id, metrics=pending[i:i + _BATCH])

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

    def log_image(self, image: Any, key: str, step: int | None = None) -> None:
        """An image: with ``step``, ``log_image(key=..., step=...)`` (one series per key, the UI's slider);
        without, an artifact file named ``key`` (``.png`` added when it has no suffix)."""
        import numpy as np

        arr = np.asarray(image)
        if arr.dtype != np.uint8:
            arr = np.clip(arr * (255.0 if arr.max() <= 1.0 else 1.0), 0, 255).astype(np.uint8)
        if step is None:
            name = key if Path(key).suffix else key + ".png"
            self._call("log_image", self.run_id, arr, artifact_file=name)
        else:
            self._call("log_image", self.run_id, arr, key=metric_name(key), step=int(step))

    def log_dataset(self, root: str | Path, context: str = "training", name: str | None = None) -> str | None:
        """Record the dataset folder ``root`` as this run's input (``log_input``); its digest is the DVC hash
        of the folder (:func:`dvc_hash`). Returns the digest (None when tracking is off or hashing failed)."""
        if not self.active:
            return None
        try:
            cache = HashCache(hash_cache_path(self.root))
            h = dvc_hash(root, cache)
            cache.save()
        except Exception as e:
            logger.warning(f"warning: MLflow dataset of {root} not recorded ({type(e).__name__}: {str(e)[:200]})")
            return None
        # what MLflow's MetaDataset over a local folder records: source type "local", source {"uri": file://...}
        self._call("log_dataset", self.run_id, name or str(root), h["md5"], Path(root).resolve().as_uri(), context)
        self.set_tags({f"{TAG_PREFIX}dataset.path": str(root), f"{TAG_PREFIX}dataset.dvc_md5": h["md5"]})
        return h["md5"]

    def tag_output(self, path: str | Path, kind: str = "output", as_path: str | Path | None = None) -> str | None:
        """Tag the run with a finished output folder: ``motionhint.<kind>.path`` (relative to the project root
        where it lies below it) and ``motionhint.<kind>.dvc_md5`` (:func:`dvc_hash`, what ``dvc.lock`` records
        for the output once DVC has hashed it after the command), ``.nfiles`` and ``.size``. Call it after the
        folder is complete and nothing writes to it any more. ``as_path``: the name to record when ``path`` is
        the temporary folder that becomes it (the hash is of the content, not of the name)."""
        if not self.active:
            return None
        p = Path(path)
        try:
            h = dvc_hash(p)
        except OSError as e:
            logger.warning(f"warning: output {p} not tagged ({e})")
            return None
        named = Path(as_path) if as_path is not None else p
        shown = str(named)
        with contextlib.suppress(ValueError):
            shown = named.resolve().relative_to((self.root or project_root()).resolve()).as_posix()
        self.set_tags({f"{TAG_PREFIX}{kind}.path": shown, f"{TAG_PREFIX}{kind}.dvc_md5": h["md5"],
                       f"{TAG_PREFIX}{kind}.nfiles": h.get("nfiles", 1), f"{TAG_PREFIX}{kind}.size": h["size"]})
        return h["md5"]


def _source_tags(root: Path, name: str, source_name: str) -> dict[str, str]:
    try:
        user = getpass.getuser()
    except Exception:  # no user name in a bare container
        user = "unknown"
    tags = {"mlflow.runName": name, "mlflow.source.name": source_name, "mlflow.source.type": "LOCAL",
            "mlflow.user": user}
    commit = git_commit(root)
    if commit != "unknown":                  # MLflow's tag only where there is a commit to name
        tags["mlflow.source.git.commit"] = commit
    return tags


def _find_or_create_parent(client: Any, exp_id: str, pid: str, root: Path) -> str:
    runs = client.search_run_ids(exp_id, f"tags.`{TAG_PREFIX}pipeline_id` = '{pid}' and "
                                         f"tags.`{TAG_PREFIX}kind` = 'pipeline'", max_results=1)
    if runs:
        return runs[0]
    return client.create_run(exp_id, run_name=pid, tags={
        f"{TAG_PREFIX}kind": "pipeline", f"{TAG_PREFIX}pipeline_id": pid,
        f"{TAG_PREFIX}git_commit": git_commit(root),
        **_source_tags(root, pid, "dvc exp run" if os.environ.get("DVC_EXP_NAME") else "dvc repro"),
    })


@contextlib.contextmanager
def _sigterm_unwinds() -> Iterator[None]:
    """While the block runs, SIGTERM raises :class:`StageKilled` (where nothing else handles it): the stage
    unwinds, atomic outputs are removed and the run is ended KILLED. The trainer installs its own handler
    while it trains (finish the step, save the resume state) and puts this one back afterwards."""
    installed, previous = False, None
    if threading.current_thread() is threading.main_thread():
        previous = signal.getsignal(signal.SIGTERM)
        if previous in (signal.SIG_DFL, None):
            def _raise(signum: int, _frame: Any) -> None:
                raise StageKilled(signum)

            signal.signal(signal.SIGTERM, _raise)
            installed = True
    try:
        yield
    finally:
        if installed:
            signal.signal(signal.SIGTERM, signal.SIG_DFL)


_OPENED: list[StageRun] = []      # the stage runs this process opened (motionhint.stage attaches its log to them)


def opened_runs() -> list[StageRun]:
    """The MLflow stage runs opened in this process so far, oldest first (only those tracking really opened)."""
    return list(_OPENED)


@contextlib.contextmanager
def stage_run(stage: str, params: Any = None, tags: dict[str, Any] | None = None,
              run_name: str | None = None, all_params: dict[str, Any] | None = None,
              dataset: str | Path | None = None, dataset_context: str = "training") -> Iterator[StageRun]:
    """Open a nested MLflow run for one stage under the pipeline's parent run.

    ``params`` is the stage's params section (a dict or dataclass); it is logged flattened and hashed into the
    ``motionhint.params_hash`` tag. ``tags`` adds e.g. system / setup / ablation. ``dataset``: the dataset root
    the stage reads, recorded with :meth:`StageRun.log_dataset` (``dataset_context``: training | evaluation).
    The run ends FINISHED, FAILED when the block raises, KILLED when it stops on a signal (the exception
    propagates); the parent takes the same status. Tracking problems only warn.
    """
    _quiet_env()
    from motionhint.config import to_dict

    root = project_root()
    section = to_dict(params) if params is not None else {}
    handle = StageRun(stage=stage)
    if os.environ.get("MOTIONHINT_TRACKING", "1") in ("0", "off", "false"):
        with _sigterm_unwinds():
            yield handle
        return
    parent = None
    try:
        from motionhint.tracking.clients import open_client

        uri = tracking_uri(all_params, root)
        exp_id = init_store(uri, experiment_name(all_params), root)
        client = open_client(uri)
        pid = pipeline_id(root)
        with _file_lock((root / ".dvc" / "tmp" / "mlflow-parent.lock") if (root / ".dvc").is_dir()
                        else Path(tempfile.gettempdir()) / "motionhint-mlflow-parent.lock"):
            parent = _find_or_create_parent(client, exp_id, pid, root)
        name = run_name or os.environ.get("DVC_STAGE") or stage
        all_tags = {
            "mlflow.parentRunId": parent,
            **_source_tags(root, name, script_name(root)),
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
        handle = StageRun(client, client.create_run(exp_id, run_name=name, tags=all_tags), stage, uri, root)
        handle.parent_id = parent
        _OPENED.append(handle)
        handle._call("update_run", parent, status="RUNNING")
        if section:
            handle.log_params(section if isinstance(section, dict) else {"value": section})
    except Exception as e:
        logger.warning(f"warning: MLflow tracking unavailable ({type(e).__name__}: {str(e)[:200]}); "
                       f"stage '{stage}' runs without it")
        handle = StageRun(stage=stage)
    if dataset is not None:
        handle.log_dataset(dataset, dataset_context)
    status = "FINISHED"
    try:
        with _sigterm_unwinds():
            yield handle
    except BaseException as e:
        status = "KILLED" if _killed(e) else \
            ("FINISHED" if isinstance(e, SystemExit) and e.code in (0, None) else "FAILED")
        raise
    finally:
        if handle.active:
            handle.flush()
            handle._call("set_terminated", handle.run_id, status)
            # the parent follows its latest stage: its end time, and FAILED / KILLED when that stage was
            if parent is not None:
                handle._call("set_terminated", parent, status)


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
