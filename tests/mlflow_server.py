"""A real MLflow tracking server on 127.0.0.1 for tests (started as a subprocess, stopped afterwards).

The port is free when it is picked, but another process can bind it before the server does: another pytest-xdist
worker starting its own server, or another test run on the same machine. So the server's store carries a random
token (a tag on its Default experiment) that whatever answers on the port must show before the tests use it, and a
server that exits before answering (its port was taken) is started again on another port. ``timeout`` bounds each
start: one took about 20 s on the idle 2-core machine and 150 s at load 5 (the store's migration included).
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import subprocess
import sys
import time
import urllib.request
import uuid
from pathlib import Path
from typing import IO, Iterator

from motionhint.tracking.server import server_env

TOKEN_TAG = "motionhint.test_server"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _shows_token(url: str, token: str) -> bool:
    """Whether the server at ``url`` answers with this store's token (False: not up yet, or another server)."""
    try:
        with urllib.request.urlopen(url + "/api/2.0/mlflow/experiments/get?experiment_id=0", timeout=2) as r:
            tags = json.load(r)["experiment"].get("tags", [])
    except (OSError, ValueError, KeyError):
        return False
    return {"key": TOKEN_TAG, "value": token} in tags


def _start(workdir: Path, db: Path, port: int, log: IO[str]) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "mlflow", "server", "--host", "127.0.0.1", "--port", str(port), "--workers", "1",
         "--backend-store-uri", f"sqlite:///{db}", "--artifacts-destination", str(workdir / "artifacts")],
        stdout=log, stderr=subprocess.STDOUT, env=server_env(os.environ))   # MLflow's job runner off


def _stop(proc: subprocess.Popen) -> None:
    proc.terminate()
    try:
        proc.wait(timeout=20)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


@contextlib.contextmanager
def mlflow_server(workdir: Path, timeout: float = 300.0, attempts: int = 3) -> Iterator[str]:
    db = workdir / "server.db"
    token = uuid.uuid4().hex
    # migrate the fresh database once before the server's worker starts, and mark it as this server's
    subprocess.run([sys.executable, "-c", "import sys; from mlflow.tracking import MlflowClient; "
                    "MlflowClient(sys.argv[1]).set_experiment_tag('0', sys.argv[2], sys.argv[3])",
                    f"sqlite:///{db}", TOKEN_TAG, token], check=True, capture_output=True)
    log_path = workdir / "server.log"
    with open(log_path, "w") as log:
        for attempt in range(1, attempts + 1):
            port = free_port()
            url = f"http://127.0.0.1:{port}"
            log.write(f"== attempt {attempt}: port {port}\n")
            log.flush()
            proc = _start(workdir, db, port, log)
            deadline = time.time() + timeout
            while not _shows_token(url, token):
                if proc.poll() is not None or time.time() > deadline:
                    break
                time.sleep(0.5)
            else:
                break                                   # ours answers
            if proc.poll() is None:                     # neither up nor gone by the deadline
                _stop(proc)
                break
        else:
            proc = None
        if proc is None or proc.poll() is not None:
            log.flush()
            raise RuntimeError(f"mlflow server did not start ({attempt} attempt(s)):\n"
                               + log_path.read_text()[-3000:])
        try:
            yield url
        finally:
            _stop(proc)
