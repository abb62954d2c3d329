"""``motionhint tracking-init`` and ``motionhint ui``."""

from __future__ import annotations

import argparse
import logging
import os
import subprocess
import sys

from motionhint.tracking import runs

logger = logging.getLogger(__name__)


def add_arguments_tracking_init(p: argparse.ArgumentParser) -> None:
    p.add_argument("--uri", default=None, help="tracking URI (default: MLFLOW_TRACKING_URI or sqlite:///<repo>/mlflow.db)")


def run_tracking_init(args: argparse.Namespace) -> int:
    uri = args.uri or runs.tracking_uri(_params())
    try:
        exp = runs.init_store(uri, runs.experiment_name(_params()))
    except Exception as e:
        logger.warning(f"warning: could not initialise the MLflow store {uri}: "
                       f"{type(e).__name__}: {str(e)[:300]}")
        return 0
    print(f"MLflow store ready: {uri} (experiment id {exp})")
    return 0


def add_arguments_ui(p: argparse.ArgumentParser) -> None:
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1: this machine only)")
    p.add_argument("--port", type=int, default=5000)
    p.add_argument("--uri", default=None, help="backend store URI (default: the project's store)")


def run_ui(args: argparse.Namespace) -> int:
    root = runs.project_root()
    uri = args.uri or runs.tracking_uri(_params(), root)
    runs.init_store(uri, runs.experiment_name(_params()), root)
    cmd = [sys.executable, "-m", "mlflow", "ui", "--host", args.host, "--port", str(args.port),
           "--backend-store-uri", uri, "--default-artifact-root", (root / "mlartifacts").as_uri()]
    print("running:", " ".join(cmd))
    print(f"open http://{args.host}:{args.port} (experiment '{runs.experiment_name(_params())}')")
    from motionhint.tracking.server import server_env

    return subprocess.call(cmd, env=server_env(os.environ))      # MLflow's GenAI job runner off: 8 idle workers


def _params() -> dict:
    from motionhint.config import load_params

    p = runs.project_root() / "params.yaml"
    try:
        return load_params(p) if p.exists() else {}
    except Exception:
        return {}
