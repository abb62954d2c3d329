"""``dvc repro`` with several stages at once: ``motionhint repro --jobs N [TARGET ...]``.

DVC runs the stages of one ``dvc repro`` one after the other, but it lets several DVC processes work in one
workspace: a stage takes read locks on its dependencies and write locks on its outputs, and the repository lock
is released while the stage's command runs (``dvc --wait-for-lock`` waits for it instead of failing). This
module walks DVC's own stage graph and keeps up to N ``dvc --wait-for-lock repro --single-item <stage>``
processes running, starting a stage once every stage it depends on has finished. Each stage is therefore run,
skipped when up to date, hashed and recorded in dvc.lock by DVC exactly as ``dvc repro`` does; only the order of
independent stages differs, and every stage's numbers are its own (none reads another's partial output).
The DVC processes run through :mod:`motionhint.repro.dvc_command`, DVC's own command line with dvc.lock read by its C YAML
loader when DVC rewrites it after a stage (the same bytes written, ~2 CPU-s a stage less once the lock is full).

On a laptop most stages of the smoke and default profiles spend their time starting Python, DVC, torch and
MLflow on one core; two at a time use both. Fine-tunes and evaluations of different rows are independent, so
a machine with more cores (or GPUs, with ``CUDA_VISIBLE_DEVICES`` per job left to the user) runs them side by
side.

The pure part, :func:`ready_stages`, decides what may start; :func:`run_stages` does the processes and their
logs (``.dvc/tmp/repro/<stage>.log``, the stage's whole output).
"""

from __future__ import annotations

import contextlib
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Mapping, Sequence

from motionhint.errors import MotionHintError

__all__ = ["StageOutcome", "stage_graph", "up_to_date_stages", "ready_stages", "run_stages", "log_path"]

SKIPPED_MARK = "didn't change, skipping"
CHECKED_MARK = "up to date: DVC found nothing changed in it or upstream of it, so motionhint repro did not start it"


@dataclass
class StageOutcome:
    stage: str
    rc: int
    wall_s: float
    peak_rss_mb: float       # the stage's process tree (DVC and the stage's command): ru_maxrss of os.wait4
    skipped: bool            # DVC found the stage up to date
    log: str                 # the stage's captured output
    cpu_s: float = 0.0       # user + system CPU of the stage's process tree (os.wait4)

    def to_dict(self) -> dict:
        return {"stage": self.stage, "wall_s": round(self.wall_s, 2), "cpu_s": round(self.cpu_s, 2),
                "peak_rss_mb": round(self.peak_rss_mb, 1), "rc": self.rc,
                **({"skipped": True} if self.skipped else {})}


def stage_graph(root: str | Path, targets: Sequence[str] = ()) -> tuple[dict[str, list[str]], list[str]]:
    """DVC's pipeline stages of the project at ``root``: ``({stage: the stages it depends on}, order)``.

    ``order`` is a topological order (dependencies first; among independent stages, DVC's own order of
    dvc.yaml). ``targets`` (stage names, or a foreach group's name for all its items) restricts both to those
    stages and everything upstream of them, as ``dvc repro TARGET`` would run.
    """
    from dvc.repo import Repo

    with Repo(str(root)) as repo:
        graph = repo.index.graph          # an edge a -> b: stage a depends on stage b
        runnable = [s for s in graph.nodes if getattr(s, "cmd", None)]
        names = {s: _address(s, root) for s in runnable}
        rank = _dvcyaml_rank(root, list(names.values()))
        if targets:
            chosen = set()
            for t in targets:
                hit = [s for s in runnable if names[s] == t or names[s].startswith(f"{t}@")]
                if not hit:
                    raise MotionHintError(f"repro: no stage '{t}' in dvc.yaml (stages: "
                                          f"{', '.join(sorted(names.values()))})")
                stack = list(hit)
                while stack:                      # the targets and everything they depend on, transitively
                    s = stack.pop()
                    if s not in chosen:
                        chosen.add(s)
                        stack.extend(d for d in graph.successors(s) if d in names)
        else:
            chosen = set(runnable)
        deps = {names[s]: sorted(names[d] for d in graph.successors(s) if d in names and d in chosen)
                for s in chosen}
    order: list[str] = []
    placed: set[str] = set()
    remaining = sorted(deps, key=lambda n: rank[n])
    while remaining:              # Kahn's algorithm, taking the earliest stage of dvc.yaml among the ready
        ready = [n for n in remaining if all(d in placed for d in deps[n])]
        if not ready:
            raise MotionHintError(f"repro: the stage graph has a cycle among {', '.join(remaining)}")
        order.append(ready[0])
        placed.add(ready[0])
        remaining.remove(ready[0])
    return deps, order


def up_to_date_stages(root: str | Path, deps: Mapping[str, Sequence[str]], order: Sequence[str]) -> set[str]:
    """The stages of ``order`` that ``dvc repro`` would skip and that no stage upstream of them will run.

    The runner asks DVC's own question (``Stage.changed``: the stage's definition, its deps' and outs' hashes)
    in its own process, stage by stage in ``order``, under the repository lock; a stage downstream of one that
    will run is not asked (DVC decides once its inputs exist). It is the method ``dvc repro`` itself asks before
    it skips a stage. Starting a ``dvc repro --single-item`` only to hear "didn't change" costs ~1.5 CPU-s a
    stage; this costs each stage the hashing its own process would have done. Empty when the repository is
    locked (another DVC command runs): every stage is then started and DVC decides.
    """
    from dvc.lock import LockError
    from dvc.repo import Repo

    fresh: set[str] = set()
    with Repo(str(root)) as repo:
        try:
            with repo.lock:
                stages = {_address(s, root): s for s in repo.index.stages}
                for name in order:
                    stage = stages.get(name)
                    if stage is None or any(d not in fresh for d in deps.get(name, ())):
                        continue
                    if not stage.changed():
                        fresh.add(name)
        except LockError:
            return set()
    return fresh


def _dvcyaml_rank(root: str | Path, names: list[str]) -> dict[str, tuple]:
    """Sort keys that put stages in the order dvc.yaml lists them (a foreach group's items in name order)."""
    import yaml

    order: dict[str, int] = {}
    with contextlib.suppress(OSError, yaml.YAMLError, AttributeError):
        doc = yaml.safe_load((Path(root) / "dvc.yaml").read_text(encoding="utf-8")) or {}
        order = {k: i for i, k in enumerate((doc.get("stages") or {}))}
    return {n: (order.get(n.split("@")[0], len(order)), n) for n in names}


def _address(stage, root: str | Path) -> str:
    """The stage's name as ``dvc repro`` takes it run from ``root`` (``name``, or ``sub/dvc.yaml:name``)."""
    rel = os.path.relpath(stage.path, root)
    return stage.name if rel == "dvc.yaml" else f"{rel}:{stage.name}"


def ready_stages(deps: Mapping[str, Sequence[str]], order: Sequence[str], done: Iterable[str],
                 started: Iterable[str], slots: int) -> list[str]:
    """The stages to start now, at most ``slots``, in ``order``: not started yet, every dependency done."""
    done, started = set(done), set(started)
    out: list[str] = []
    for name in order:
        if len(out) >= slots:
            break
        if name not in started and all(d in done for d in deps.get(name, ())):
            out.append(name)
    return out


def log_path(root: str | Path, stage: str) -> Path:
    safe = "".join(c if c.isalnum() or c in "@-_." else "_" for c in stage)
    return Path(root) / ".dvc" / "tmp" / "repro" / f"{safe}.log"


def _dvc_env(jobs: int, env: Mapping[str, str] | None) -> dict[str, str]:
    out = dict(os.environ if env is None else env)
    # the stages' `python` is this environment's, whether or not it is activated
    out["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{out.get('PATH', '')}"
    out.pop("DVC_ROOT", None)
    if jobs > 1:
        # OpenMP threads that spin while they wait starve the other stage's threads on a shared core (a
        # training step several times slower); passive waiting changes no number
        out.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    return out


def run_stages(root: str | Path, jobs: int = 1, targets: Sequence[str] = (), force: bool = False,
               env: Mapping[str, str] | None = None,
               on_event: Callable[[str, str, StageOutcome | None], None] | None = None,
               tracking_server: bool = False) -> list[StageOutcome]:
    """Bring the stages of ``targets`` (all when empty) up to date with at most ``jobs`` stages at once.

    ``on_event(kind, stage, outcome)`` is told ``start`` (outcome None) and ``end``. After a failed stage no
    further stage starts; the ones running finish (their results are kept, as DVC keeps those of finished
    stages). Returns the outcomes in the order the stages ended; a stage never started has none.
    ``tracking_server``: where the stages log to a SQLite store, run a private MLflow server on it meanwhile
    (:mod:`motionhint.tracking.server`) and give its URL to each stage that starts once it answers.
    Without ``force``, the stages that :func:`up_to_date_stages` finds up to date are not started: each ends at
    once as skipped (its log says so), as ``dvc repro`` would have skipped it.
    SIGINT / SIGTERM while waiting are passed to the running stages (which save their resume state), then this
    waits for them and re-raises. Each stage runs in a session of its own, so a terminal's Ctrl-C reaches it
    once, through this function, not also directly; a runner killed outright (SIGKILL) leaves its running
    stages to finish on their own.
    """
    if jobs < 1:
        raise MotionHintError(f"repro: --jobs must be >= 1, not {jobs}")
    root = Path(root)
    deps, order = stage_graph(root, targets)
    fresh = set() if force else up_to_date_stages(root, deps, order)
    run_env = _dvc_env(jobs, env)
    events: queue.Queue = queue.Queue()
    running: dict[str, subprocess.Popen] = {}
    done: set[str] = set()
    outcomes: list[StageOutcome] = []
    failed = False
    server = None
    for name in order:
        if name in fresh:
            log = log_path(root, name)
            log.parent.mkdir(parents=True, exist_ok=True)
            log.write_text(CHECKED_MARK + "\n", encoding="utf-8")
            outcome = StageOutcome(name, 0, 0.0, 0.0, True, str(log))
            outcomes.append(outcome)
            done.add(name)
            if on_event:
                on_event("end", name, outcome)
    if tracking_server and len(done) < len(deps):
        from motionhint.tracking.server import LocalServer, store_to_serve

        store = store_to_serve(root, run_env)
        if store is not None:
            server = LocalServer(root, store, run_env, log_path(root, "mlflow-server"))
    store_env = run_env.get("MLFLOW_TRACKING_URI")

    def start(name: str) -> None:
        if server is not None:      # the server once it answers; the store itself before (or if it stopped)
            url = server.url()
            if url:
                run_env["MLFLOW_TRACKING_URI"] = url
            elif store_env is None:
                run_env.pop("MLFLOW_TRACKING_URI", None)
            else:
                run_env["MLFLOW_TRACKING_URI"] = store_env
        log = log_path(root, name)
        log.parent.mkdir(parents=True, exist_ok=True)
        # DVC's command line, reading dvc.lock with its C loader when it rewrites the lock (motionhint.repro.dvc_command)
        cmd = [sys.executable, "-m", "motionhint.repro.dvc_command", "--wait-for-lock", "repro", "--single-item",
               *(["-f"] if force else []), name]
        fh = open(log, "w", encoding="utf-8")
        t0 = time.perf_counter()
        # a session of its own: a terminal's Ctrl-C reaches this runner only, which passes it on once (a stage
        # that got it twice, from the terminal and from here, could be stopped while saving its resume state)
        proc = subprocess.Popen(cmd, cwd=root, env=run_env, stdout=fh, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, start_new_session=True)
        running[name] = proc

        def wait() -> None:
            _, status, usage = os.wait4(proc.pid, 0)
            proc.returncode = os.waitstatus_to_exitcode(status)
            fh.close()
            text = log.read_text(encoding="utf-8", errors="replace")
            events.put(StageOutcome(name, proc.returncode, time.perf_counter() - t0, usage.ru_maxrss / 1024,
                                    proc.returncode == 0 and SKIPPED_MARK in text, str(log),
                                    usage.ru_utime + usage.ru_stime))

        threading.Thread(target=wait, name=f"wait-{name}", daemon=True).start()
        if on_event:
            on_event("start", name, None)

    def forward(signum: int) -> None:
        """The signal to each running stage's command (DVC ignores SIGINT while its command runs, and reports
        the command's failure itself, releasing its locks); to DVC where no command runs yet."""
        import psutil

        for proc in running.values():
            if proc.returncode is not None:
                continue
            try:
                receivers = psutil.Process(proc.pid).children(recursive=True) or [psutil.Process(proc.pid)]
            except psutil.Error:
                continue
            for r in receivers:
                with contextlib.suppress(psutil.Error):
                    r.send_signal(signum)

    class _Terminated(Exception):
        pass

    def on_sigterm(signum: int, _frame) -> None:
        raise _Terminated()

    previous = None
    if threading.current_thread() is threading.main_thread():
        previous = signal.signal(signal.SIGTERM, on_sigterm)
    try:
        while True:
            if not failed:
                for name in ready_stages(deps, order, done, set(running) | done | {o.stage for o in outcomes},
                                         jobs - len(running)):
                    start(name)
            if not running:
                break
            outcome = events.get()
            running.pop(outcome.stage)
            outcomes.append(outcome)
            if outcome.rc == 0:
                done.add(outcome.stage)
            else:
                failed = True
            if on_event:
                on_event("end", outcome.stage, outcome)
    except BaseException as e:      # Ctrl-C or SIGTERM while stages run: stop them cleanly, then report it
        forward(int(signal.SIGINT) if isinstance(e, KeyboardInterrupt) else int(signal.SIGTERM))
        while running:
            outcome = events.get()
            running.pop(outcome.stage)
            outcomes.append(outcome)
        if isinstance(e, _Terminated):
            raise SystemExit(143) from None
        raise
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
        if server is not None:
            server.stop()
    return outcomes
