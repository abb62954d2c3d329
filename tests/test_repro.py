"""``motionhint repro --jobs N``: DVC's own stages, several at once, on a small real DVC project."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from motionhint.errors import MotionHintError
from motionhint.repro.runner import CHECKED_MARK, SKIPPED_MARK, ready_stages, run_stages, stage_graph, up_to_date_stages

# a diamond: src -> (left, right) -> join; `left` waits until `right` has started (a file it writes), so the
# pipeline can only finish when two stages run at the same time
WAIT = """import os, sys, time
t = time.time() + 60
while not os.path.exists('right.started') and time.time() < t:
    time.sleep(0.05)
if not os.path.exists('right.started'):
    sys.exit(3)
"""


def _py(code: str) -> str:
    return f"python -c {json.dumps(code)}"


def make_project(root: Path, fail_right: bool = False, rendezvous: bool = True) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "GIT_AUTHOR_NAME": "t", "GIT_AUTHOR_EMAIL": "t@e", "GIT_COMMITTER_NAME": "t",
           "GIT_COMMITTER_EMAIL": "t@e"}
    right = "open('right.started', 'w').close(); " + ("import sys; sys.exit(4)" if fail_right else
                                                       "open('right.txt', 'w').write(open('src.txt').read() + 'R')")
    (root / "left.py").write_text((WAIT if rendezvous else "")
                                  + "open('left.txt', 'w').write(open('src.txt').read() + 'L')\n")
    stages = {
        "src": {"cmd": _py("open('src.txt', 'w').write('s')"), "outs": ["src.txt"]},
        "left": {"cmd": "python left.py", "deps": ["src.txt", "left.py"], "outs": ["left.txt"]},
        "right": {"cmd": _py(right), "deps": ["src.txt"], "outs": ["right.txt"]},
        "join": {"cmd": _py("open('join.txt', 'w').write(open('left.txt').read() + open('right.txt').read())"),
                 "deps": ["left.txt", "right.txt"], "outs": ["join.txt"]},
    }
    (root / "dvc.yaml").write_text(yaml.safe_dump({"stages": stages}, sort_keys=False))
    for cmd in (["git", "init", "-q"], [sys.executable, "-m", "dvc", "init", "-q"],
                ["git", "add", "-A"], ["git", "commit", "-qm", "init"]):
        subprocess.run(cmd, cwd=root, env=env, check=True, capture_output=True)
    return root


def test_ready_stages_respects_dependencies_order_and_slots():
    deps = {"a": [], "b": ["a"], "c": ["a"], "d": ["b", "c"], "e": []}
    order = ["a", "e", "b", "c", "d"]
    assert ready_stages(deps, order, done=[], started=[], slots=4) == ["a", "e"]
    assert ready_stages(deps, order, done=["a"], started=["a", "e"], slots=1) == ["b"]
    assert ready_stages(deps, order, done=["a"], started=["a", "e", "b"], slots=2) == ["c"]
    assert ready_stages(deps, order, done=["a", "b"], started=["a", "b", "c", "e"], slots=2) == []
    assert ready_stages(deps, order, done=["a", "b", "c"], started=["a", "b", "c"], slots=2) == ["e", "d"]
    assert ready_stages(deps, order, done=[], started=[], slots=0) == []


def test_stage_graph_is_dvcs(tmp_path):
    proj = make_project(tmp_path / "p")
    deps, order = stage_graph(proj)
    assert deps == {"src": [], "left": ["src"], "right": ["src"], "join": ["left", "right"]}
    assert order == ["src", "left", "right", "join"]
    deps, order = stage_graph(proj, ["left"])
    assert deps == {"src": [], "left": ["src"]} and order == ["src", "left"]
    with pytest.raises(MotionHintError, match="no stage 'nope'"):
        stage_graph(proj, ["nope"])


@pytest.mark.slow
def test_two_jobs_run_independent_stages_at_once_and_dvc_records_them(tmp_path):
    proj = make_project(tmp_path / "p")
    events = []
    out = run_stages(proj, jobs=2, on_event=lambda kind, name, o: events.append((kind, name)))
    assert [o.rc for o in out] == [0, 0, 0, 0], [Path(o.log).read_text()[-2000:] for o in out if o.rc]
    assert (proj / "join.txt").read_text() == "sLsR"
    assert events[0] == ("start", "src") and events[-1] == ("end", "join")
    assert events.index(("start", "join")) > max(events.index(("end", "left")), events.index(("end", "right")))
    st = subprocess.run([sys.executable, "-m", "dvc", "status", "--json"], cwd=proj, capture_output=True,
                        text=True, check=True)
    assert json.loads(st.stdout or "{}") == {}, st.stdout          # dvc.lock holds every stage
    assert set(yaml.safe_load((proj / "dvc.lock").read_text())["stages"]) == {"src", "left", "right", "join"}
    events.clear()
    again = run_stages(proj, jobs=2, on_event=lambda kind, name, o: events.append((kind, name)))
    assert [o.skipped for o in again] == [True] * 4
    # all four found up to date by one DVC status before anything starts: no DVC process is started
    assert [kind for kind, _ in events] == ["end"] * 4
    assert all(CHECKED_MARK in Path(o.log).read_text() for o in again)


@pytest.mark.slow
def test_only_what_may_have_changed_is_started(tmp_path):
    """After an edit of left.py, the stages upstream and beside it are not started; left runs; join, downstream
    of a stage that runs, is started and DVC itself skips it (left's output is the same)."""
    proj = make_project(tmp_path / "p", rendezvous=False)
    assert [o.rc for o in run_stages(proj, jobs=2)] == [0] * 4
    (proj / "left.py").write_text((proj / "left.py").read_text() + "# an edit that changes no output\n")
    assert up_to_date_stages(proj, *stage_graph(proj)) == {"src", "right"}
    started = []
    out = {o.stage: o for o in run_stages(proj, jobs=2,
                                          on_event=lambda kind, name, o: started.append(name) if kind == "start"
                                          else None)}
    assert sorted(started) == ["join", "left"]
    assert out["src"].skipped and out["right"].skipped and not out["left"].skipped and out["join"].skipped
    assert CHECKED_MARK in Path(out["src"].log).read_text()
    assert SKIPPED_MARK in Path(out["join"].log).read_text()
    assert [o.stage for o in run_stages(proj, jobs=1, force=True) if not o.skipped] == ["src", "left", "right",
                                                                                         "join"]


@pytest.mark.slow
def test_a_failed_stage_stops_what_depends_on_it(tmp_path):
    proj = make_project(tmp_path / "p", fail_right=True, rendezvous=False)
    out = {o.stage: o for o in run_stages(proj, jobs=2)}
    assert out["right"].rc != 0 and "join" not in out
    assert out["src"].rc == 0
    assert "right" in Path(out["right"].log).name
    r = subprocess.run([sys.executable, "-m", "motionhint", "repro", "--jobs", "2", "--no-server", "--cwd",
                        str(proj)], capture_output=True, text=True)
    assert r.returncode == 1
    assert "--- right (exit" in r.stderr and "1 failed" in r.stdout


def test_jobs_must_be_positive(tmp_path):
    with pytest.raises(MotionHintError, match="--jobs must be >= 1"):
        run_stages(tmp_path, jobs=0)


@pytest.mark.slow
def test_sigterm_stops_the_running_stages_and_exits_143(tmp_path):
    import signal
    import time

    proj = make_project(tmp_path / "p", rendezvous=True)
    (proj / "right.py").write_text("import time\nopen('right.started', 'w').close()\ntime.sleep(120)\n")
    params = yaml.safe_load((proj / "dvc.yaml").read_text())
    params["stages"]["right"]["cmd"] = "python right.py"
    (proj / "dvc.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    p = subprocess.Popen([sys.executable, "-m", "motionhint", "repro", "--jobs", "2", "--cwd", str(proj)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while not (proj / "right.started").exists() and time.time() < deadline:
        time.sleep(0.1)
    assert (proj / "right.started").exists()
    p.send_signal(signal.SIGTERM)
    out, err = p.communicate(timeout=120)
    assert p.returncode == 143, (out, err)
    assert not (proj / "join.txt").exists()
    import psutil

    def stage_alive() -> bool:
        for proc in psutil.process_iter(["cmdline", "cwd"]):
            try:
                if "right.py" in (proc.info["cmdline"] or []) and proc.info["cwd"] == str(proj):
                    return True
            except (psutil.Error, OSError):
                continue
        return False

    deadline = time.time() + 30
    while stage_alive() and time.time() < deadline:
        time.sleep(0.2)
    assert not stage_alive(), "the stage's command outlived the runner"
    assert not _server_alive(proj), "the runner's MLflow server outlived it"


def _server_alive(proj) -> bool:
    import psutil

    for proc in psutil.process_iter(["cmdline", "cwd"]):
        try:
            cmd = " ".join(proc.info["cmdline"] or [])
            if ("mlflow" in cmd or "tracking_server" in cmd) and proc.info["cwd"] == str(proj):
                return True
        except (psutil.Error, OSError):
            continue
    return False


# a stage that logs an MLflow run and writes the tracking URI it was given; `src` first waits until the runner's
# server answers (its port from the server's log), so that the stages after it start with the server up
LOG_STAGE = r"""import json, os, re, sys, time, urllib.request
from pathlib import Path
from motionhint.tracking.runs import stage_run

name = sys.argv[1]
if name == "src":
    log, t = Path(".dvc/tmp/repro/mlflow-server.log"), time.time() + 300
    while time.time() < t:
        m = re.search(r"127\.0\.0\.1:(\d+)", log.read_text() if log.exists() else "")
        try:
            if m and urllib.request.urlopen(f"http://127.0.0.1:{m.group(1)}/health", timeout=2).status == 200:
                break
        except OSError:
            pass
        time.sleep(0.2)
    time.sleep(1.5)         # the runner's own check polls every 0.25 s
with stage_run(name, params={"stage": name}) as run:
    run.log_metrics({"value": len(name)})
    Path(name + ".txt").write_text(os.environ.get("MLFLOW_TRACKING_URI", ""))
    run.log_artifact(name + ".txt", "out")
print("mlflow imported:", "mlflow" in sys.modules)
"""


@pytest.mark.slow
def test_the_runners_mlflow_server_carries_the_runs_of_the_stages_after_it_is_up(tmp_path):
    from motionhint.tracking.runs import stage_runs

    proj = tmp_path / "p"
    proj.mkdir()
    (proj / "log.py").write_text(LOG_STAGE)
    (proj / "params.yaml").write_text("seed: 0\n")
    stages = {"src": {"cmd": "python log.py src", "deps": ["log.py"], "outs": ["src.txt"]},
              "left": {"cmd": "python log.py left", "deps": ["src.txt"], "outs": ["left.txt"]},
              "right": {"cmd": "python log.py right", "deps": ["src.txt"], "outs": ["right.txt"]}}
    (proj / "dvc.yaml").write_text(yaml.safe_dump({"stages": stages}, sort_keys=False))
    (proj / ".gitignore").write_text("mlflow.db\nmlartifacts/\n")
    env = {**os.environ, "GIT_AUTHOR_NAME": "t", "GIT_AUTHOR_EMAIL": "t@e", "GIT_COMMITTER_NAME": "t",
           "GIT_COMMITTER_EMAIL": "t@e", "MLFLOW_TRACKING_URI": "", "DVC_EXP_NAME": "served"}
    env.pop("MLFLOW_TRACKING_URI")
    for cmd in (["git", "init", "-q"], [sys.executable, "-m", "dvc", "init", "-q"],
                ["git", "add", "-A"], ["git", "commit", "-qm", "init"]):
        subprocess.run(cmd, cwd=proj, env=env, check=True, capture_output=True)
    out = run_stages(proj, jobs=2, env=env, tracking_server=True)
    assert [o.rc for o in out] == [0, 0, 0], [Path(o.log).read_text()[-3000:] for o in out]
    seen = {n: (proj / f"{n}.txt").read_text() for n in stages}
    assert seen["src"] == ""                         # started before the server answered: the store itself
    assert seen["left"] == seen["right"] and seen["left"].startswith("http://127.0.0.1:")
    logs = {o.stage: Path(o.log).read_text() for o in out}
    assert "mlflow imported: True" in logs["src"] and "mlflow imported: False" in logs["left"]
    runs = stage_runs(f"sqlite:///{proj / 'mlflow.db'}")
    (parent,) = [r for r in runs if r["tags"]["motionhint.kind"] == "pipeline"]
    st = {r["name"]: r for r in runs if r["tags"]["motionhint.kind"] == "stage"}
    assert set(st) == set(stages) and parent["name"] == "served"
    for name, r in st.items():
        assert r["status"] == "FINISHED" and r["tags"]["mlflow.parentRunId"] == parent["run_id"]
        assert r["metrics"] == {"value": len(name)} and r["params"] == {"stage": name}
        # artifacts in the project's folder either way, where a later `dvc repro` (no server) puts its own
        art = proj / "mlartifacts" / r["run_id"] / "artifacts" / "out" / f"{name}.txt"
        assert art.read_text() == seen[name]
    assert not _server_alive(proj)


# a stage that counts the SIGINTs it gets: after the first it waits 3 s for a second, then stops as a trainer
# does after saving its resume state
COUNT_SIGINT = """import signal, sys, time
got = []
signal.signal(signal.SIGINT, lambda s, f: got.append(time.time()))
open('right.started', 'w').close()
t = time.time() + 120
while not got and time.time() < t:
    time.sleep(0.05)
time.sleep(3)
open('right.sigints', 'w').write(str(len(got)))
sys.exit(130)
"""


@pytest.mark.slow
def test_a_terminals_ctrl_c_reaches_each_stage_once(tmp_path):
    """Ctrl-C in a terminal signals the whole foreground process group: the stages, in sessions of their own,
    get it once, passed on by the runner, not a second time directly."""
    import signal
    import time

    proj = make_project(tmp_path / "p", rendezvous=True)
    (proj / "right.py").write_text(COUNT_SIGINT)
    params = yaml.safe_load((proj / "dvc.yaml").read_text())
    params["stages"]["right"]["cmd"] = "python right.py"
    (proj / "dvc.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    # the runner leads a process group of its own, as a shell's foreground job does; SIGINT back to its default
    # there (a test run started in the background, `make test &`, hands its children SIGINT ignored, and a
    # Python started so never raises KeyboardInterrupt: the stage would then count 0)
    p = subprocess.Popen([sys.executable, "-m", "motionhint", "repro", "--jobs", "2", "--cwd", str(proj)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.time() + 120
    while not (proj / "right.started").exists() and time.time() < deadline:
        time.sleep(0.1)
    assert (proj / "right.started").exists()
    time.sleep(0.5)
    os.killpg(p.pid, signal.SIGINT)             # what the terminal does on Ctrl-C
    out, err = p.communicate(timeout=120)
    assert p.returncode != 0, (out, err)
    assert (proj / "right.sigints").read_text() == "1", (out, err)
    assert not (proj / "join.txt").exists()


@pytest.mark.slow
def test_the_runners_server_stops_when_the_runner_is_killed_outright(tmp_path):
    """SIGKILL leaves no handler to stop the server: the kernel tells it (PR_SET_PDEATHSIG), and it stops."""
    import signal
    import time

    import psutil

    code = ("import sys, os\nfrom pathlib import Path\nfrom motionhint.tracking.server import LocalServer\n"
            "root = Path(sys.argv[1])\n"
            "s = LocalServer(root, f'sqlite:///{root}/mlflow.db', dict(os.environ), root / 'server.log')\n"
            "assert s.ready.wait(300), (root / 'server.log').read_text()\n"
            "print(s.proc.pid, flush=True)\nimport time; time.sleep(600)\n")
    runner = subprocess.Popen([sys.executable, "-c", code, str(tmp_path)], stdout=subprocess.PIPE, text=True)
    try:
        server_pid = int(runner.stdout.readline())
        tree = [psutil.Process(server_pid), *psutil.Process(server_pid).children(recursive=True)]
        assert len(tree) >= 2                           # mlflow's command and its uvicorn server
        runner.send_signal(signal.SIGKILL)
        runner.wait(timeout=30)
        gone, alive = psutil.wait_procs(tree, timeout=60)
        assert not alive, [p.cmdline() for p in alive]
    finally:
        if runner.poll() is None:
            runner.kill()
