"""The two ways a stage talks to an MLflow store, behind one small interface (used by :mod:`motionhint.tracking.runs`).

- :class:`RestClient`: MLflow's public REST API (``/api/2.0/mlflow/...``) over ``urllib``, for ``http(s)://``
  tracking URIs. It imports nothing of MLflow, so a stage that logs to a server starts in a fraction of a second
  instead of the 3-5 CPU-s that ``import mlflow`` and its client take. Artifacts go where the run's
  ``artifact_uri`` says: copied into a ``file://`` folder (what the project's own server and the SQLite store
  use), or uploaded to the server's artifact proxy (``mlflow-artifacts:``). Anything else (an ``s3://`` root,
  an image series for the UI's slider) is handed to MLflow's own client, imported only then.
- :class:`MlflowClientBackend`: MLflow's ``MlflowClient``, for every other URI (``sqlite:///``, ``file:``,
  ``databricks``, ...), or for a server when ``MOTIONHINT_MLFLOW_CLIENT=mlflow``.

Both take plain data: metrics as ``(key, value, timestamp_ms, step)``, params as ``(key, value)``, a dataset as
name, digest and source URI; both record the same run (tests/test_tracking.py compares them field by
field on a real server). Errors raise; :class:`motionhint.tracking.runs.StageRun` turns them into one warning.

Server settings are MLflow's documented environment variables: ``MLFLOW_HTTP_REQUEST_TIMEOUT`` (seconds),
``MLFLOW_TRACKING_TOKEN`` (bearer), ``MLFLOW_TRACKING_USERNAME`` / ``MLFLOW_TRACKING_PASSWORD`` (basic),
``MLFLOW_TRACKING_INSECURE_TLS`` and ``MLFLOW_TRACKING_SERVER_CERT_PATH``.
"""

from __future__ import annotations

import base64
import json
import os
import shutil
import tempfile
import time
import urllib.error
import urllib.parse
import urllib.request
from pathlib import Path
from typing import Any, Sequence

__all__ = ["RestError", "RestClient", "MlflowClientBackend", "open_client", "uses_rest"]

Metric = tuple[str, float, int, int]         # key, value, timestamp (ms), step
Param = tuple[str, str]


class RestError(RuntimeError):
    """A request the server refused or could not answer: ``code`` is MLflow's ``error_code`` (or ``HTTP_<n>``)."""

    def __init__(self, what: str, code: str, message: str):
        super().__init__(f"{what}: {code}: {message}")
        self.code = code


def uses_rest(uri: str) -> bool:
    """Whether :func:`open_client` talks REST for ``uri`` (an ``http(s)://`` server, unless
    ``MOTIONHINT_MLFLOW_CLIENT=mlflow`` asks for MLflow's own client)."""
    return (uri.startswith(("http://", "https://"))
            and os.environ.get("MOTIONHINT_MLFLOW_CLIENT", "").strip().lower() != "mlflow")


def open_client(uri: str) -> "RestClient | MlflowClientBackend":
    return RestClient(uri) if uses_rest(uri) else MlflowClientBackend(uri)


def _now_ms() -> int:
    return int(time.time() * 1000)


def _json_text(obj: Any, name: str) -> str:
    if Path(name).suffix.lower() in (".yaml", ".yml"):
        import yaml

        return yaml.safe_dump(obj, default_flow_style=False)
    return json.dumps(obj, indent=2)


class RestClient:
    """MLflow's REST API at ``uri`` (``http(s)://host[:port][/prefix]``)."""

    def __init__(self, uri: str):
        self.uri = uri.rstrip("/")
        self.timeout = float(os.environ.get("MLFLOW_HTTP_REQUEST_TIMEOUT") or 120)
        self._headers = {"Content-Type": "application/json"}
        token = os.environ.get("MLFLOW_TRACKING_TOKEN")
        user, password = os.environ.get("MLFLOW_TRACKING_USERNAME"), os.environ.get("MLFLOW_TRACKING_PASSWORD")
        if token:
            self._headers["Authorization"] = f"Bearer {token}"
        elif user and password:
            self._headers["Authorization"] = "Basic " + base64.b64encode(f"{user}:{password}".encode()).decode()
        self._context = None
        if self.uri.startswith("https://"):
            import ssl

            if os.environ.get("MLFLOW_TRACKING_INSECURE_TLS", "").lower() in ("1", "true"):
                self._context = ssl._create_unverified_context()
            elif os.environ.get("MLFLOW_TRACKING_SERVER_CERT_PATH"):
                self._context = ssl.create_default_context(cafile=os.environ["MLFLOW_TRACKING_SERVER_CERT_PATH"])
        self._artifact_uris: dict[str, str] = {}
        self._fallback: MlflowClientBackend | None = None

    # -- transport ------------------------------------------------------------------------------------------

    def _request(self, method: str, path: str, body: Any = None, data: bytes | None = None,
                 query: dict[str, str] | None = None, headers: dict[str, str] | None = None) -> dict:
        url = self.uri + path + ("?" + urllib.parse.urlencode(query) if query else "")
        if body is not None:
            data = json.dumps(body).encode("utf-8")
        req = urllib.request.Request(url, data=data, method=method, headers={**self._headers, **(headers or {})})
        what = f"MLflow {method} {path}"
        try:
            with urllib.request.urlopen(req, timeout=self.timeout, context=self._context) as r:
                raw = r.read()
        except urllib.error.HTTPError as e:
            raw = e.read()
            try:
                err = json.loads(raw)
                raise RestError(what, str(err.get("error_code") or f"HTTP_{e.code}"),
                                str(err.get("message") or raw[:300])) from None
            except (ValueError, AttributeError):
                raise RestError(what, f"HTTP_{e.code}", raw[:300].decode("utf-8", "replace")) from None
        except (urllib.error.URLError, OSError) as e:
            raise RestError(what, "UNREACHABLE", str(getattr(e, "reason", e))) from None
        if not raw:
            return {}
        try:
            return json.loads(raw)
        except ValueError:
            raise RestError(what, "BAD_RESPONSE", raw[:300].decode("utf-8", "replace")) from None

    def _post(self, endpoint: str, body: dict) -> dict:
        return self._request("POST", f"/api/2.0/mlflow/{endpoint}", body)

    # -- experiments and runs -------------------------------------------------------------------------------

    def experiment_id(self, name: str) -> str | None:
        try:
            r = self._request("GET", "/api/2.0/mlflow/experiments/get-by-name", query={"experiment_name": name})
        except RestError as e:
            if e.code == "RESOURCE_DOES_NOT_EXIST":
                return None
            raise
        return r["experiment"]["experiment_id"]

    def create_experiment(self, name: str, artifact_location: str | None = None) -> str:
        body = {"name": name, **({"artifact_location": artifact_location} if artifact_location else {})}
        try:
            return self._post("experiments/create", body)["experiment_id"]
        except RestError as e:
            if e.code == "RESOURCE_ALREADY_EXISTS":     # another stage created it meanwhile
                found = self.experiment_id(name)
                if found is not None:
                    return found
            raise

    def search_run_ids(self, experiment_id: str, filter_string: str, max_results: int = 1) -> list[str]:
        r = self._post("runs/search", {"experiment_ids": [experiment_id], "filter": filter_string,
                                       "run_view_type": "ACTIVE_ONLY", "max_results": max_results})
        return [run["info"]["run_id"] for run in r.get("runs", [])]

    def create_run(self, experiment_id: str, run_name: str, tags: dict[str, str]) -> str:
        r = self._post("runs/create", {
            "experiment_id": experiment_id, "run_name": run_name, "start_time": _now_ms(),
            "user_id": tags.get("mlflow.user", "unknown"),
            "tags": [{"key": k, "value": str(v)} for k, v in tags.items()]})
        info = r["run"]["info"]
        self._artifact_uris[info["run_id"]] = info.get("artifact_uri", "")
        return info["run_id"]

    def log_batch(self, run_id: str, metrics: Sequence[Metric] = (), params: Sequence[Param] = ()) -> None:
        body: dict[str, Any] = {"run_id": run_id}
        if metrics:
            body["metrics"] = [{"key": k, "value": v, "timestamp": ts, "step": step} for k, v, ts, step in metrics]
        if params:
            body["params"] = [{"key": k, "value": v} for k, v in params]
        self._post("runs/log-batch", body)

    def set_tag(self, run_id: str, key: str, value: str) -> None:
        self._post("runs/set-tag", {"run_id": run_id, "key": key, "value": str(value)})

    def update_run(self, run_id: str, status: str) -> None:
        self._post("runs/update", {"run_id": run_id, "status": status})

    def set_terminated(self, run_id: str, status: str = "FINISHED") -> None:
        self._post("runs/update", {"run_id": run_id, "status": status, "end_time": _now_ms()})

    def log_dataset(self, run_id: str, name: str, digest: str, source_uri: str, context: str) -> None:
        """A dataset input as MLflow's ``MetaDataset`` over a local folder records it."""
        self._post("runs/log-inputs", {"run_id": run_id, "datasets": [{
            "tags": [{"key": "mlflow.data.context", "value": context}],
            "dataset": {"name": name, "digest": digest, "source_type": "local",
                        "source": json.dumps({"uri": source_uri})}}]})

    # -- artifacts ------------------------------------------------------------------------------------------

    def _artifact_uri(self, run_id: str) -> str:
        if run_id not in self._artifact_uris:
            r = self._request("GET", "/api/2.0/mlflow/runs/get", query={"run_id": run_id})
            self._artifact_uris[run_id] = r["run"]["info"].get("artifact_uri", "")
        return self._artifact_uris[run_id]

    def _mlflow(self) -> "MlflowClientBackend":
        if self._fallback is None:
            self._fallback = MlflowClientBackend(self.uri)
        return self._fallback

    def _put_file(self, run_id: str, local: Path, rel: str) -> bool:
        """Store one file as artifact ``rel`` of the run; False where only MLflow's client knows the root."""
        root = self._artifact_uri(run_id)
        parsed = urllib.parse.urlparse(root)
        rel = rel.strip("/")
        if parsed.scheme == "file" or (not parsed.scheme and root.startswith("/")):
            dest = Path(urllib.parse.unquote(parsed.path)) / rel
            dest.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(local, dest)
            return True
        if parsed.scheme == "mlflow-artifacts":
            base = self.uri if not parsed.netloc else f"{urllib.parse.urlparse(self.uri).scheme}://{parsed.netloc}"
            path = urllib.parse.quote(f"{parsed.path.strip('/')}/{rel}")
            req_client = self if base == self.uri else RestClient(base)
            req_client._request("PUT", f"/api/2.0/mlflow-artifacts/artifacts/{path}", data=local.read_bytes(),
                                headers={"Content-Type": "application/octet-stream"})
            return True
        return False

    def log_artifact(self, run_id: str, local_path: str, artifact_path: str | None = None) -> None:
        p = Path(local_path)
        rel = f"{artifact_path}/{p.name}" if artifact_path else p.name
        if not self._put_file(run_id, p, rel):
            self._mlflow().log_artifact(run_id, local_path, artifact_path)

    def log_artifacts(self, run_id: str, local_dir: str, artifact_path: str | None = None) -> None:
        base = Path(local_dir)
        files = sorted(f for f in base.rglob("*") if f.is_file())
        for f in files:
            rel = f.relative_to(base).as_posix()
            if not self._put_file(run_id, f, f"{artifact_path}/{rel}" if artifact_path else rel):
                self._mlflow().log_artifacts(run_id, local_dir, artifact_path)
                return

    def _log_temp(self, run_id: str, name: str, write) -> None:
        with tempfile.TemporaryDirectory(prefix="motionhint-artifact-") as tmp:
            f = Path(tmp) / Path(name).name
            write(f)
            parent = Path(name).parent.as_posix()
            self.log_artifact(run_id, str(f), None if parent in ("", ".") else parent)

    def log_dict(self, run_id: str, obj: Any, name: str) -> None:
        self._log_temp(run_id, name, lambda f: f.write_text(_json_text(obj, name), encoding="utf-8"))

    def log_figure(self, run_id: str, fig: Any, name: str) -> None:
        self._log_temp(run_id, name, lambda f: fig.savefig(f))

    def log_image(self, run_id: str, image: Any, artifact_file: str | None = None, key: str | None = None,
                  step: int | None = None) -> None:
        if key is None and artifact_file:
            from PIL import Image

            self._log_temp(run_id, artifact_file, lambda f: Image.fromarray(image).save(f))
        else:        # an image series (the UI's step slider): MLflow's own file naming and thumbnails
            self._mlflow().log_image(run_id, image, key=key, step=step)


class MlflowClientBackend:
    """MLflow's own ``MlflowClient`` behind :class:`RestClient`'s interface (``sqlite:``, ``file:``, ...)."""

    def __init__(self, uri: str):
        from mlflow.tracking import MlflowClient

        self.uri = uri
        self.client = MlflowClient(tracking_uri=uri)

    def experiment_id(self, name: str) -> str | None:
        exp = self.client.get_experiment_by_name(name)
        return None if exp is None else exp.experiment_id

    def create_experiment(self, name: str, artifact_location: str | None = None) -> str:
        return self.client.create_experiment(name, artifact_location=artifact_location)

    def search_run_ids(self, experiment_id: str, filter_string: str, max_results: int = 1) -> list[str]:
        from mlflow.entities import ViewType

        runs = self.client.search_runs([experiment_id], filter_string=filter_string,
                                       run_view_type=ViewType.ACTIVE_ONLY, max_results=max_results)
        return [r.info.run_id for r in runs]

    def create_run(self, experiment_id: str, run_name: str, tags: dict[str, str]) -> str:
        return self.client.create_run(experiment_id, run_name=run_name, tags=tags).info.run_id

    def log_batch(self, run_id: str, metrics: Sequence[Metric] = (), params: Sequence[Param] = ()) -> None:
        from mlflow.entities import Metric as M, Param as P

        self.client.log_batch(run_id, metrics=[M(k, v, ts, step) for k, v, ts, step in metrics],
                              params=[P(k, v) for k, v in params])

    def set_tag(self, run_id: str, key: str, value: str) -> None:
        self.client.set_tag(run_id, key, str(value))

    def update_run(self, run_id: str, status: str) -> None:
        self.client.update_run(run_id, status=status)

    def set_terminated(self, run_id: str, status: str = "FINISHED") -> None:
        self.client.set_terminated(run_id, status)

    def log_dataset(self, run_id: str, name: str, digest: str, source_uri: str, context: str) -> None:
        from mlflow.entities import Dataset, DatasetInput, InputTag

        ds = Dataset(name=name, digest=digest, source_type="local", source=json.dumps({"uri": source_uri}))
        self.client.log_inputs(run_id, datasets=[DatasetInput(ds, tags=[InputTag("mlflow.data.context", context)])])

    def log_artifact(self, run_id: str, local_path: str, artifact_path: str | None = None) -> None:
        self.client.log_artifact(run_id, local_path, artifact_path)

    def log_artifacts(self, run_id: str, local_dir: str, artifact_path: str | None = None) -> None:
        self.client.log_artifacts(run_id, local_dir, artifact_path)

    def log_dict(self, run_id: str, obj: Any, name: str) -> None:
        self.client.log_dict(run_id, obj, name)

    def log_figure(self, run_id: str, fig: Any, name: str) -> None:
        self.client.log_figure(run_id, fig, name)

    def log_image(self, run_id: str, image: Any, artifact_file: str | None = None, key: str | None = None,
                  step: int | None = None) -> None:
        if key is None:
            self.client.log_image(run_id, image, artifact_file=artifact_file)
        else:
            self.client.log_image(run_id, image, key=key, step=step)
