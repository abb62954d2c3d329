"""Take docs/mlflow_compare.png: the MLflow UI comparing the Table III rows' evaluate runs on the ATE of 09 and 10.

    python docs/mlflow_screenshot.py [--store mlflow.db] [--out docs/mlflow_compare.png] [--seed 0]

Serves the project's MLflow store (``mlflow server`` on 127.0.0.1, a free port), finds the evaluate runs of the
latest pipeline run (``tags.motionhint.stage = 'evaluate'``, one fine-tuning seed: ``--seed``) for the MonoDepth2
rows, opens MLflow's compare page for them in headless Chromium, closes the assistant
panel, puts ``09/ate_m`` and ``10/ate_m`` (or the given ``--metrics``) in the parallel-coordinates plot and
saves the page as a PNG. A documentation tool, not part of the pipeline: it needs Playwright (``pip install
playwright``; its own browser download is not needed) and a Chromium (Debian: ``apt-get install chromium``,
``--chromium /usr/bin/chromium``).
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _post(base: str, path: str, body: dict) -> dict:
    req = urllib.request.Request(f"{base}/api/2.0/mlflow/{path}", data=json.dumps(body).encode(),
                                 headers={"Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=30) as r:
        return json.load(r)


def _search(base: str, experiment: str, flt: str) -> list[dict]:
    runs, token = [], None
    while True:
        body = {"experiment_ids": [experiment], "filter": flt, "max_results": 1000}
        if token:
            body["page_token"] = token
        out = _post(base, "runs/search", body)
        runs += out.get("runs", [])
        token = out.get("next_page_token")
        if not token:
            return runs


def _tags(run: dict) -> dict[str, str]:
    return {t["key"]: t["value"] for t in run["data"].get("tags", [])}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--store", default=str(ROOT / "mlflow.db"), help="the SQLite store (default: mlflow.db)")
    ap.add_argument("--out", default=str(ROOT / "docs" / "mlflow_compare.png"))
    ap.add_argument("--experiment", default="motionhint")
    ap.add_argument("--system", default="monodepth2", help="the rows of this system (Table III: monodepth2)")
    ap.add_argument("--metrics", nargs="+", default=["09/ate_m", "10/ate_m"])
    ap.add_argument("--seed", default="0", help="each row's evaluate run of this fine-tuning seed (every seed of "
                    "a row is its own run, tag motionhint.seed)")
    ap.add_argument("--chromium", default="/usr/bin/chromium")
    ap.add_argument("--width", type=int, default=1680)
    ap.add_argument("--height", type=int, default=1050)
    args = ap.parse_args()

    from playwright.sync_api import sync_playwright

    store = Path(args.store).resolve()
    if not store.is_file():
        ap.error(f"{store}: no MLflow store (run the pipeline first)")
    port = _free_port()
    base = f"http://127.0.0.1:{port}"
    mlflow = Path(sys.executable).parent / "mlflow"
    server = subprocess.Popen([str(mlflow if mlflow.exists() else "mlflow"), "server", "--backend-store-uri",
                               f"sqlite:///{store}", "--host", "127.0.0.1", "--port", str(port), "--workers", "1"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        for _ in range(120):
            try:
                urllib.request.urlopen(f"{base}/health", timeout=2)
                break
            except OSError:
                time.sleep(1)
        else:
            raise SystemExit("mlflow server did not answer in 120 s")
        exps = _post(base, "experiments/search", {"max_results": 1000})["experiments"]
        exp = next((e["experiment_id"] for e in exps if e["name"] == args.experiment), None)
        if exp is None:
            raise SystemExit(f"no experiment {args.experiment!r} in {store}")
        runs = _search(base, exp, "tags.`motionhint.stage` = 'evaluate'")
        runs = [r for r in runs if _tags(r).get("motionhint.system") == args.system
                and _tags(r).get("motionhint.seed", args.seed) == args.seed and r["data"].get("metrics")]
        if not runs:
            raise SystemExit(f"no evaluate runs of {args.system} in {store}")
        # the latest pipeline run's evaluate runs, one per row (its last evaluation of each)
        pipeline = max({_tags(r).get("motionhint.pipeline_id") for r in runs},
                       key=lambda p: max(r["info"]["start_time"] for r in runs
                                         if _tags(r).get("motionhint.pipeline_id") == p))
        latest: dict[str, dict] = {}
        for r in sorted(runs, key=lambda r: r["info"]["start_time"]):
            if _tags(r).get("motionhint.pipeline_id") == pipeline:
                latest[r["info"]["run_name"]] = r
        ids = [r["info"]["run_id"] for _, r in sorted(latest.items())]
        url = f"{base}/#/compare-runs?runs={json.dumps(ids)}&experiments={json.dumps([exp])}"
        print(f"{len(ids)} evaluate runs of pipeline {pipeline}: {', '.join(sorted(latest))}", file=sys.stderr)
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=args.chromium, args=["--no-sandbox", "--headless=new"])
            page = browser.new_page(viewport={"width": args.width, "height": args.height})
            page.goto(url)
            page.get_by_text("Parallel Coordinates Plot").first.wait_for(timeout=60000)
            page.wait_for_timeout(2000)
            close = page.get_by_role("button", name="Close")
            if close.count():
                close.first.click()                     # MLflow's assistant panel
            page.get_by_role("button", name="Clear All").click()
            page.wait_for_timeout(500)
            metrics_box = page.locator("input[role=combobox]").nth(1)   # the first one: parameters (none:
            for m in args.metrics:                                       # every row's evaluation reads the same)
                metrics_box.click()
                page.keyboard.type(m)
                page.keyboard.press("Enter")
            page.keyboard.press("Escape")
            page.wait_for_timeout(2500)
            page.get_by_text("Comparing").first.scroll_into_view_if_needed()
            tmp = Path(args.out).with_suffix(".tmp.png")
            page.screenshot(path=str(tmp))
            browser.close()
        os.replace(tmp, args.out)
        print(json.dumps({"out": str(args.out), "runs": len(ids), "pipeline": pipeline, "metrics": args.metrics}))
        return 0
    finally:
        server.terminate()
        server.wait(timeout=30)


if __name__ == "__main__":
    raise SystemExit(main())
