"""A private MLflow tracking server on 127.0.0.1 over the project's SQLite store, while ``motionhint repro`` runs.

A stage that logs to the SQLite store directly imports MLflow, opens its SQLAlchemy store and logs through them:
3-5.6 CPU-s a stage of the smoke profile (measured side by side, docs/performance.md), in each of the pipeline's
50 stages. A stage that logs to a server goes through :class:`motionhint.tracking.clients.RestClient` and imports
nothing of MLflow. So the runner starts one ``mlflow server`` for the whole run (~10 CPU-s, once; ~0.2-0.4 CPU-s
of requests a stage) and hands its URL to the stages
that start once it answers; the stages started before log to the store directly, as ``dvc repro`` does. Either
way the runs land in the same store with the same content, and their artifacts in the same
``<project root>/mlartifacts`` folder (the server does not proxy artifacts: ``--no-serve-artifacts`` with that
folder as its default root, the location the stages give the experiment they create).

The server is started as ``python -m motionhint.tracking.server ...``, which first creates or upgrades the store
and the experiment (:func:`motionhint.tracking.runs.init_store`, under the store's lock, so that a stage starting
beside it does not race the migration) and then becomes ``mlflow server`` (``os.execv``). It binds a free port on
127.0.0.1, runs one worker, and has MLflow's job runner off (``MLFLOW_SERVER_ENABLE_JOB_EXECUTION=false``: it
would start eight worker processes for GenAI jobs, ~28 CPU-s, that this project never submits). Its output goes
to ``.dvc/tmp/repro/mlflow-server.log``. A server that does not come up, or stops, only means the remaining stages
log to the store directly.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path
from typing import Mapping

__all__ = ["LocalServer", "server_command", "store_to_serve"]

READY_TIMEOUT_S = 300.0          # a start took ~11 s on the idle 2-core machine, ~150 s at load 5


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def server_env(env: Mapping[str, str]) -> dict[str, str]:
    """The server's environment: MLflow's job runner off unless asked for, no tracking URI of its own."""
    out = dict(env)
    out.setdefault("MLFLOW_SERVER_ENABLE_JOB_EXECUTION", "false")
    out.pop("MLFLOW_TRACKING_URI", None)
    return out


def server_command(backend_uri: str, artifact_root: str, port: int, host: str = "127.0.0.1") -> list[str]:
    """``mlflow server`` for ``backend_uri``, artifacts in ``artifact_root`` (not proxied), one worker."""
    return [sys.executable, "-m", "mlflow", "server", "--host", host, "--port", str(port), "--workers", "1",
            "--backend-store-uri", backend_uri, "--default-artifact-root", artifact_root, "--no-serve-artifacts"]


def store_to_serve(root: Path, env: Mapping[str, str]) -> str | None:
    """The SQLite store the stages of ``root`` would log to under ``env``, or None where a server would not help
    (tracking off, a tracking server already, a ``file:`` or other store)."""
    from motionhint.config import load_params

    if env.get("MOTIONHINT_TRACKING", "1") in ("0", "off", "false"):
        return None
    uri = env.get("MLFLOW_TRACKING_URI") or ""
    if not uri:
        params: dict = {}
        with contextlib.suppress(Exception):
            params = load_params(root / "params.yaml")
        uri = ((params.get("tracking") or {}).get("uri") or "") or f"sqlite:///{root.resolve() / 'mlflow.db'}"
    return uri if uri.startswith("sqlite:") else None


def _experiment(root: Path, env: Mapping[str, str]) -> str:
    from motionhint.config import load_params
    from motionhint.tracking import runs

    params: dict = {}
    with contextlib.suppress(Exception):
        params = load_params(root / "params.yaml")
    return env.get("MLFLOW_EXPERIMENT_NAME") or ((params.get("tracking") or {}).get("experiment")) or \
        runs.experiment_name({})


def _stop_with_parent():
    """What the server's process runs before ``exec`` (Linux): ask for SIGTERM when the thread that started it
    ends, so that a runner killed outright (SIGKILL) does not leave it behind. Looked up here, in the parent: the
    child of a forking process with threads should call, not import. None elsewhere."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        import ctypes

        prctl = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None
    return lambda: prctl(1, int(signal.SIGTERM))          # PR_SET_PDEATHSIG


class LocalServer:
    """``mlflow server`` over ``backend_uri`` on a free port of 127.0.0.1, started in a session of its own.

    :meth:`url` is the server's URL once it answers ``/health`` (a thread watches), None before that and after
    the server stopped. :meth:`stop` ends it (SIGTERM to its process group, then SIGKILL after 20 s).
    """

    def __init__(self, root: str | Path, backend_uri: str, env: Mapping[str, str], log_path: str | Path,
                 timeout: float = READY_TIMEOUT_S):
        self.root = Path(root).resolve()
        self.backend_uri = backend_uri
        self.port = free_port()
        self.address = f"http://127.0.0.1:{self.port}"
        self.log_path = Path(log_path)
        self.ready = threading.Event()
        self.started_at = time.perf_counter()
        self.ready_after_s: float | None = None
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        self._log = open(self.log_path, "w", encoding="utf-8")
        cmd = [sys.executable, "-m", "motionhint.tracking.server", "--root", str(self.root),
               "--backend-uri", backend_uri, "--experiment", _experiment(self.root, env), "--port", str(self.port)]
        self.proc = subprocess.Popen(cmd, cwd=self.root, env=server_env(env), stdout=self._log,
                                     stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, start_new_session=True,
                                     preexec_fn=_stop_with_parent())
        self._watch = threading.Thread(target=self._wait_ready, args=(timeout,), name="mlflow-server",
                                       daemon=True)
        self._watch.start()

    def _wait_ready(self, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while self.proc.poll() is None and time.monotonic() < deadline:
            try:
                with urllib.request.urlopen(self.address + "/health", timeout=2) as r:
                    if r.status == 200 and self.proc.poll() is None:
                        self.ready_after_s = time.perf_counter() - self.started_at
                        self.ready.set()
                        return
            except OSError:
                pass
            time.sleep(0.25)

    def url(self) -> str | None:
        return self.address if self.ready.is_set() and self.proc.poll() is None else None

    def stop(self) -> None:
        if self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()
        self._log.close()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m motionhint.tracking.server",
                                description="Create or upgrade the MLflow store and its experiment, then run "
                                            "`mlflow server` on it (127.0.0.1, artifacts in <root>/mlartifacts).")
    p.add_argument("--root", required=True, help="project root (its mlartifacts folder holds the artifacts)")
    p.add_argument("--backend-uri", required=True, help="the store, e.g. sqlite:////path/mlflow.db")
    p.add_argument("--experiment", default="motionhint")
    p.add_argument("--port", type=int, required=True)
    args = p.parse_args(argv)
    from motionhint.tracking import runs

    root = Path(args.root).resolve()
    runs.init_store(args.backend_uri, args.experiment, root)
    cmd = server_command(args.backend_uri, (root / "mlartifacts").as_uri(), args.port)
    sys.stdout.flush()
    os.execv(cmd[0], cmd)
    return 0        # not reached


if __name__ == "__main__":
    raise SystemExit(main())
