"""The SSM-VO training loop: learning, hooks, logging, schedules, checkpoints and bit-identical resumption."""

from __future__ import annotations

import json
import os
import signal

import numpy as np
import pytest
import torch

from motionhint.config import from_dict
from motionhint.errors import CheckpointError, DatasetError, MotionHintError, ParamsError
from motionhint.runtime import seed_everything
from motionhint.ssmvo.data import TripletDataset
from motionhint.ssmvo.resume import CHECKPOINT_NAME, TrainingInterrupted
from motionhint.ssmvo.sampling import EpochBatchSampler
from motionhint.ssmvo.systems import SystemConfig, build_system
from motionhint.ssmvo.train_params import TrainConfig, load_pretrain_settings, lr_at
from motionhint.ssmvo.trainer import HISTORY_NAME, disparity_image, train

S = 64          # the smallest size the ResNet encoders take (a 2x2 map at stride 32)


@pytest.fixture(autouse=True)
def one_thread():
    """One intra-op thread: steady timings on a shared 2-core machine; results stay deterministic."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def shifted_texture_frames(root, n, height, width, shift=3, seed=0):
    """Replace a sequence's frames by views of one smooth texture moving sideways ``shift`` pixels a frame
    (a camera translating along a textured wall), so that the photometric losses can be explained."""
    import cv2

    from motionhint import kitti

    rng = np.random.default_rng(seed)
    big = rng.random((height // 4 + 2, (width + shift * n) // 4 + 2, 3)).astype(np.float32)
    big = cv2.resize(big, (big.shape[1] * 4, big.shape[0] * 4), interpolation=cv2.INTER_CUBIC)
    big = (np.clip(big, 0, 1) * 255).astype(np.uint8)
    for name in sorted(p.name for p in (root / "sequences").iterdir()):
        for i in range(n):
            frame = np.ascontiguousarray(big[:height, i * shift: i * shift + width])
            kitti.write_image(root / "sequences" / name / "image_2" / f"{i:06d}.png", frame)
    return root


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    """The module's dataset, written once: the tests only read it (their outputs go to their own tmp_path)."""
    from conftest import build_kitti

    r = build_kitti(tmp_path_factory.mktemp("trainer"), sequences={"00": 4, "01": 4}, size=(S, 2 * S))
    return shifted_texture_frames(r, 4, S, 2 * S)


_REFERENCE: dict = {}


def _reference(root):
    """An uninterrupted monodepth2 run (2 epochs, batch 2, no loader workers, seed 0) on ``root``: its final
    state and history, trained once for the tests that compare a stopped-and-resumed run with it. Callers get
    copies, so that no test can change what the next one compares with."""
    import copy

    if root not in _REFERENCE:
        system = _system()
        hist = train(system, _dataset(root), _cfg(epochs=2, num_workers=0), device="cpu", progress=False)
        _REFERENCE[root] = (_params(system), hist)
    state, hist = _REFERENCE[root]
    return {k: v.clone() for k, v in state.items()}, copy.deepcopy(hist)


def _dataset(root, seed=0, augment=True):
    return TripletDataset(root, ["00", "01"], S, S, augment=augment, seed=seed)


_BUILT: dict = {}


def _system(name="monodepth2", seed=0):
    """A freshly initialised system (built once per name and seed, then copied: building is the slow part)."""
    import copy

    if (name, seed) not in _BUILT:
        seed_everything(seed)
        _BUILT[(name, seed)] = build_system(name, SystemConfig(height=S, width=S))
    return copy.deepcopy(_BUILT[(name, seed)])


def _cfg(**kw):
    base = dict(epochs=2, batch_size=2, lr=1e-3, num_workers=0, log_every=1, disp_image_every=0, seed=0)
    base.update(kw)
    return TrainConfig(**base)


class Recorder:
    """A tracker with the stage-run API that keeps what it is given."""

    def __init__(self):
        self.metrics, self.images = [], []

    def log_metrics(self, metrics, step=None):
        self.metrics.append((step, dict(metrics)))

    def log_image(self, image, key, step=None):
        self.images.append((key, step, np.asarray(image)))


def _params(system):
    return {k: v.detach().clone() for k, v in system.state_dict().items()}


def _assert_same_state(a, b):
    assert a.keys() == b.keys()
    diff = [k for k in a if not torch.equal(a[k], b[k])]
    assert not diff, f"{len(diff)} tensors differ, e.g. {diff[:3]}"


# ------------------------------------------------------------------------------------------------------------

def test_config_is_strict():
    cfg = from_dict(TrainConfig, {"epochs": 3, "lr_milestones": [2]}, "pretrain.common.train")
    assert cfg.epochs == 3 and cfg.batch_size == 12
    with pytest.raises(ParamsError, match="pretrain.common.train: unknown key 'epoch'"):
        from_dict(TrainConfig, {"epoch": 3}, "pretrain.common.train")
    with pytest.raises(ParamsError, match="lr_milestones"):
        from_dict(TrainConfig, {"lr_milestones": [5, 2]}, "t")
    with pytest.raises(ParamsError, match="batch_size"):
        from_dict(TrainConfig, {"batch_size": 0}, "t")


def test_lr_schedule():
    cfg = TrainConfig(lr=1e-4, lr_milestones=[15], lr_gamma=0.1)
    assert [lr_at(cfg, e) for e in (0, 14, 15, 19)] == pytest.approx([1e-4, 1e-4, 1e-5, 1e-5])
    two = TrainConfig(lr=1.0, lr_milestones=[1, 3], lr_gamma=0.5)
    assert [lr_at(two, e) for e in range(5)] == [1.0, 0.5, 0.5, 0.25, 0.25]


def test_sampler_shards_are_disjoint_and_deterministic():
    n, b, w = 23, 3, 2
    shards = [EpochBatchSampler(n, b, seed=4, world_size=w, rank=r) for r in range(w)]
    assert shards[0].steps_per_epoch == 23 // 6
    for s in shards:
        s.set_epoch(5)
    batches = [list(s) for s in shards]
    flat = [i for bs in batches for batch in bs for (_, i) in batch]
    assert len(flat) == len(set(flat)) == 3 * 6
    assert all(e == 5 for bs in batches for batch in bs for (e, _) in batch)
    again = EpochBatchSampler(n, b, seed=4, world_size=w, rank=1)
    again.set_epoch(5, start_step=2)
    assert list(again) == batches[1][2:] and len(again) == 1
    other = EpochBatchSampler(n, b, seed=4, world_size=w, rank=1)
    other.set_epoch(6)
    assert list(other) != batches[1]
    capped = EpochBatchSampler(n, b, seed=4, max_steps=2)
    assert capped.steps_per_epoch == 2 and len(capped) == 2


@pytest.mark.slow
def test_train_learns_saves_and_logs(root, tmp_path):
    ds = _dataset(root, augment=False)
    system = _system()
    rec = Recorder()
    cfg = _cfg(epochs=3, disp_image_every=4, lr_milestones=[2], lr_gamma=0.5)
    out = tmp_path / "out"
    hist = train(system, ds, cfg, out_dir=out, resume_dir=None, device="cpu", tracker=rec, progress=False)
    steps = len(ds) // 2
    assert steps == 2 and hist["global_step"] == 3 * steps and len(hist["loss"]) == 3 * steps
    losses = [e["loss"] for e in hist["epochs"]]
    assert losses[-1] < losses[0], losses                       # it learns on a fixed set
    assert [e["lr"] for e in hist["epochs"]] == pytest.approx([1e-3, 1e-3, 5e-4])
    assert {"photometric", "smoothness"} <= set(hist["epochs"][0])
    # native checkpoint + history in out_dir
    assert {"encoder.pth", "depth.pth", "pose_encoder.pth", "pose.pth", HISTORY_NAME} <= {p.name for p in out.iterdir()}
    saved = json.loads((out / HISTORY_NAME).read_text())
    assert saved["loss"] == pytest.approx(hist["loss"])
    # tracker: per-step metrics and disparity images
    steps_logged = [s for s, m in rec.metrics if "train/loss" in m]
    assert steps_logged == list(range(1, 3 * steps + 1))
    assert all("train/lr" in m and "train/photometric" in m for s, m in rec.metrics if "train/loss" in m)
    assert any("epoch/loss" in m for _, m in rec.metrics)
    assert [(k, step) for k, step, _ in rec.images] == [("disparity", 4)]
    assert rec.images[0][2].shape == (S, S, 3) and rec.images[0][2].dtype == np.uint8


def test_hooks(root):
    ds = _dataset(root)
    system = _system()
    seen_hook, seen_cb = [], []
    params0 = {k: v.detach().clone() for k, v in system.named_parameters()}

    def hook(batch, output, step):
        seen_hook.append(step)
        assert batch["images"].shape == (2, 3, 3, S, S) and output.rel_prev.shape == (2, 6)
        return output.loss * 0.0, {"motion": torch.tensor(0.5), "weight": 2.0}

    def callback(batch, output, step):
        seen_cb.append((step, batch["frame"].tolist()))

    hist = train(system, ds, _cfg(epochs=1), device="cpu", loss_hook=hook, step_callback=callback, progress=False)
    steps = len(ds) // 2
    assert seen_hook == list(range(steps)) and [s for s, _ in seen_cb] == list(range(steps))
    assert hist["logs"][0]["motion"] == 0.5 and hist["logs"][0]["weight"] == 2.0
    assert hist["loss"] == [0.0] * steps
    # a zero total loss leaves every parameter where it was (Adam's first step of a zero gradient is 0)
    for k, v in system.named_parameters():
        assert torch.equal(v.detach(), params0[k]), k


@pytest.mark.slow
def test_resume_after_sigterm_is_bit_identical(root, tmp_path):
    """Uninterrupted vs. stopped by SIGTERM mid-epoch and resumed (other worker counts): the same weights."""
    ref_state, ref = _reference(root)

    res = tmp_path / "resume"
    # OpenCV's thread pool busy in this (the parent) process before loader workers fork: they must not hang
    import cv2
    cv2.setNumThreads(2)
    cv2.resize(np.zeros((1500, 1500, 3), np.uint8), (700, 700), interpolation=cv2.INTER_AREA)

    def stop_at_2(batch, output, step):
        if step == 2:                                   # epoch 2, after its first step
            os.kill(os.getpid(), signal.SIGTERM)

    previous = signal.getsignal(signal.SIGTERM)
    with pytest.raises(TrainingInterrupted, match="SIGTERM at epoch 2, step 1") as err:
        train(_system(), _dataset(root), _cfg(epochs=2, num_workers=1),
              resume_dir=res, device="cpu", step_callback=stop_at_2, progress=False)
    assert err.value.exit_code == 143
    assert signal.getsignal(signal.SIGTERM) == previous          # handler restored
    ck = torch.load(res / CHECKPOINT_NAME, weights_only=True)
    assert (ck["epoch"], ck["step_in_epoch"], ck["global_step"]) == (1, 1, 3)

    fresh = _system()
    hist = train(fresh, _dataset(root), _cfg(epochs=2, num_workers=2),
                 resume_dir=res, device="cpu", progress=False)
    assert hist["resumed_at"] == [3]
    assert hist["loss"] == ref["loss"]
    _assert_same_state(ref_state, fresh.state_dict())
    assert [e["loss"] for e in hist["epochs"]] == [e["loss"] for e in ref["epochs"]]


# A training process as a user starts it: it builds the system of _system() and trains with loader workers;
# at global step 2 it tells the test so and waits until the test has sent its signal (to the whole process
# group, as Ctrl-C in a terminal or `dvc queue kill` do), so that the step the signal arrives in is known.
TRAIN_SCRIPT = """
import multiprocessing, sys, time
from pathlib import Path
import torch
from motionhint.runtime import seed_everything
from motionhint.ssmvo.data import TripletDataset
from motionhint.ssmvo.resume import TrainingInterrupted
from motionhint.ssmvo.systems import SystemConfig, build_system
from motionhint.ssmvo.train_params import TrainConfig
from motionhint.ssmvo.trainer import train


def main():
    root, resume, out, S, mark = sys.argv[1], Path(sys.argv[2]), Path(sys.argv[3]), int(sys.argv[4]), sys.argv[5]
    multiprocessing.set_start_method(sys.argv[6])
    torch.set_num_threads(1)
    seed_everything(0)
    system = build_system("monodepth2", SystemConfig(height=S, width=S))
    ds = TripletDataset(root, ["00", "01"], S, S, augment=True, seed=0)
    cfg = TrainConfig(epochs=2, batch_size=2, lr=1e-3, num_workers=2, log_every=1, disp_image_every=0, seed=0)

    def wait_for_signal(batch, output, step):
        if step == 2 and mark != "-":
            Path(mark + ".reached").touch()
            deadline = time.time() + 120
            while not Path(mark + ".sent").exists() and time.time() < deadline:
                time.sleep(0.05)
            time.sleep(1.0)                   # a worker the signal ended has exited by now
            print(f"loader workers alive after the signal: {len(multiprocessing.active_children())}",
                  file=sys.stderr)

    try:
        train(system, ds, cfg, resume_dir=resume, device="cpu", step_callback=wait_for_signal, progress=False)
    except TrainingInterrupted as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(e.exit_code)
    out.mkdir(parents=True, exist_ok=True)
    torch.save(system.state_dict(), out / "state.pt")


if __name__ == "__main__":
    main()
"""


@pytest.mark.slow
def test_sigint_to_a_training_process_saves_state_and_resumes_identically(root, tmp_path):
    """A real training subprocess with two loader workers gets SIGINT (process group, as from Ctrl-C): it
    finishes the step, writes its resume state and exits 130 without a worker dying; run again, it ends with
    the weights of an uninterrupted run. The workers start by ``forkserver`` (Python 3.14's default on Linux):
    a forked worker inherits the trainer's handler, a fresh one would die of SIGINT unless it ignores it."""
    import subprocess
    import sys
    import time

    ref_state, ref = _reference(root)
    res, out, mark = tmp_path / "resume", tmp_path / "out", str(tmp_path / "mark")
    script = tmp_path / "train_script.py"
    script.write_text(TRAIN_SCRIPT)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    argv = [sys.executable, str(script), str(root), str(res), str(out), str(S)]
    proc = subprocess.Popen(argv + [mark, "forkserver"], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)
    try:
        deadline = time.time() + 300
        while not os.path.exists(mark + ".reached"):
            assert proc.poll() is None, proc.communicate()[1][-3000:]
            assert time.time() < deadline, "the training process never reached step 2"
            time.sleep(0.1)
        os.killpg(proc.pid, signal.SIGINT)                    # the trainer and its loader workers
        open(mark + ".sent", "w").close()
        _, err = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err[-3000:]
    assert "training stopped by SIGINT at epoch 2, step 1 (global step 3)" in err
    assert "loader workers alive after the signal: 2" in err, err[-3000:]
    assert "KeyboardInterrupt" not in err and "Traceback" not in err, err[-3000:]
    ck = torch.load(res / CHECKPOINT_NAME, weights_only=True)
    assert (ck["epoch"], ck["step_in_epoch"], ck["global_step"]) == (1, 1, 3)
    assert not out.exists()

    again = subprocess.run(argv + ["-", "fork"], env=env, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0, again.stderr[-3000:]
    assert "resuming from" in again.stderr
    _assert_same_state(ref_state, torch.load(out / "state.pt", weights_only=True))
    ck = torch.load(res / CHECKPOINT_NAME, weights_only=True)
    assert ck["history"]["loss"] == ref["loss"] and ck["history"]["resumed_at"] == [3]


def test_sigint_in_process_is_treated_like_sigterm(root, tmp_path):
    """In the trainer's own process SIGINT stops at the step's end like SIGTERM (no KeyboardInterrupt), and
    the previous SIGINT handler is back afterwards."""
    def stop_at_1(batch, output, step):
        if step == 1:
            os.kill(os.getpid(), signal.SIGINT)

    previous = signal.getsignal(signal.SIGINT)
    with pytest.raises(TrainingInterrupted, match="SIGINT at epoch 1, step 2") as err:
        train(_system(), _dataset(root), _cfg(epochs=1), resume_dir=tmp_path / "r", device="cpu",
              step_callback=stop_at_1, progress=False)
    assert err.value.exit_code == 130 and err.value.signum == signal.SIGINT
    assert signal.getsignal(signal.SIGINT) is previous
    assert torch.load(tmp_path / "r" / CHECKPOINT_NAME, weights_only=True)["global_step"] == 2


@pytest.mark.slow
def test_resume_after_crash_from_step_checkpoint(root, tmp_path):
    """SC-Depth, a crash (exception) in the third step, checkpoints every 2 steps: resume from step 2."""
    cfg = _cfg(epochs=1, batch_size=1, max_steps_per_epoch=3, checkpoint_every=2)
    ref_sys = _system("scdepth")
    ref = train(ref_sys, _dataset(root, seed=7), cfg, device="cpu", progress=False)

    def crash(batch, output, step):
        if step == 2:
            raise RuntimeError("simulated crash")

    res = tmp_path / "resume"
    with pytest.raises(RuntimeError, match="simulated crash"):
        train(_system("scdepth"), _dataset(root, seed=7), cfg, resume_dir=res, device="cpu", step_callback=crash,
              progress=False)
    ck = torch.load(res / CHECKPOINT_NAME, weights_only=True)
    assert ck["global_step"] == 2
    fresh = _system("scdepth")
    hist = train(fresh, _dataset(root, seed=7), cfg, resume_dir=res, device="cpu", progress=False)
    assert hist["loss"] == ref["loss"]
    _assert_same_state(ref_sys.state_dict(), fresh.state_dict())
    # the state at the end of training: running again finds nothing left to do
    ck = torch.load(res / CHECKPOINT_NAME, weights_only=True)
    assert (ck["epoch"], ck["step_in_epoch"], ck["global_step"]) == (1, 0, 3)
    third = _system("scdepth")
    again = train(third, _dataset(root, seed=7), cfg, resume_dir=res, device="cpu", progress=False)
    assert again["global_step"] == 3 and again["resumed_at"] == [2, 3]
    _assert_same_state(ref_sys.state_dict(), third.state_dict())


@pytest.mark.slow
def test_mismatched_or_corrupt_checkpoint(root, tmp_path, caplog, monkeypatch):
    ds = _dataset(root)
    res = tmp_path / "resume"
    train(_system(), ds, _cfg(epochs=1, max_steps_per_epoch=1), resume_dir=res, device="cpu", progress=False)
    # another batch size: the old state does not apply; a fresh run starts (here: with nothing to do)
    hist = train(_system(), ds, _cfg(epochs=0, batch_size=1), resume_dir=res, device="cpu", progress=False)
    assert hist["resumed_at"] == [] and "other settings or starting weights; starting afresh" in caplog.text
    caplog.clear()
    # other starting weights (another seed, another init_from): not this run's state either
    hist = train(_system(seed=1), ds, _cfg(epochs=0), resume_dir=res, device="cpu", progress=False)
    assert hist["resumed_at"] == [] and "starting afresh" in caplog.text
    caplog.clear()
    # the same run after a change to the library's source: the state is not resumed into other code
    import motionhint.runtime as rt

    train(_system(), ds, _cfg(epochs=1, max_steps_per_epoch=1), resume_dir=res, device="cpu", progress=False)
    monkeypatch.setattr(rt, "source_digest", lambda *a, **k: "changed-code")
    caplog.clear()
    hist = train(_system(), ds, _cfg(epochs=1, max_steps_per_epoch=1), resume_dir=res, device="cpu", progress=False)
    assert hist["resumed_at"] == [] and "starting afresh" in caplog.text
    monkeypatch.undo()
    (res / CHECKPOINT_NAME).write_bytes(b"truncated")
    with pytest.raises(CheckpointError, match="last.pt"):
        train(_system(), ds, _cfg(epochs=0), resume_dir=res, device="cpu", progress=False)


def test_resume_digest_covers_the_code_training_loads_only():
    """The resume fingerprint hashes the library modules loaded when training starts: the pre-training's own
    imports load no SLAM engine, importer or benchmark renderer, so a change there does not refuse a resume."""
    import subprocess
    import sys

    code = ("import json\n"
            "from motionhint.ssmvo import inference, trainer, data, systems, train_params, pretrain, distributed\n"
            "from motionhint.tracking import runs\n"
            "from motionhint import kitti, fileio, shared_params, config\n"
            "from motionhint.runtime import loaded_modules, source_digest\n"
            "mods = loaded_modules()\n"
            "from motionhint.ssmvo.resume import training_modules\n"
            "untracked = source_digest(training_modules())\n"
            "from motionhint.tracking import clients, server\n"
            "print(json.dumps({'mods': mods, 'loaded': source_digest(mods), 'again': source_digest(mods),\n"
            "                  'all': source_digest(), 'untracked': untracked,\n"
            "                  'tracked': source_digest(training_modules())}))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)})
    res = json.loads(out.stdout.strip().splitlines()[-1])
    mods = res["mods"]
    assert "motionhint.ssmvo.trainer" in mods and "motionhint.ssmvo.losses" in mods
    strays = [m for m in mods if m.split(".")[1:2] and m.split(".")[1] in ("slam", "importer", "synthetic")]
    assert strays == []
    assert res["loaded"] == res["again"] and res["loaded"] != res["all"]
    # tracking on or off (MLflow's client modules loaded or not) is the same training code
    assert res["untracked"] == res["tracked"]


def test_errors(root):
    ds = _dataset(root)
    with pytest.raises(DatasetError, match="fewer than one batch"):
        train(_system(), ds, _cfg(batch_size=64), device="cpu", progress=False)

    def bad(batch, output, step):
        return output.loss * float("nan"), {}

    with pytest.raises(MotionHintError, match="loss became nan"):
        train(_system(), ds, _cfg(epochs=1), device="cpu", loss_hook=bad, progress=False)


def test_disparity_image():
    d = torch.linspace(0, 1, 12).reshape(1, 3, 4)
    img = disparity_image(d)
    assert img.shape == (3, 4, 3) and img.dtype == np.uint8
    assert img[0, 0].sum() < img[2, 3].sum()               # magma: dark for far, bright for near


def test_pretrain_settings():
    params = {"seed": 3, "pretrain": {
        "common": {"height": 64, "width": 192, "train": {"epochs": 2, "batch_size": 4}},
        "monodepth2": {"model": {"smoothness_weight": 0.01}, "train": {"batch_size": 6}},
        "scdepth": {}}}
    st = load_pretrain_settings(params, "monodepth2")
    assert (st.height, st.width, st.model.height, st.model.width) == (64, 192, 64, 192)
    assert st.train.batch_size == 6 and st.train.epochs == 2 and st.train.seed == 3
    assert st.model.smoothness_weight == 0.01 and st.cache == "memory"
    assert load_pretrain_settings(params, "scdepth").train.batch_size == 4
    params["pretrain"]["scdepth"] = {"height": 256, "width": 832}
    sc = load_pretrain_settings(params, "scdepth")
    assert (sc.height, sc.width, sc.model.height, sc.model.width) == (256, 832, 256, 832)
    bad = json.loads(json.dumps(params))
    bad["pretrain"]["scdepth"] = {"model": {"height": 128}}
    with pytest.raises(ParamsError, match="set pretrain.common.height"):
        load_pretrain_settings(bad, "scdepth")
    bad["pretrain"]["scdepth"] = {"train": {"epochz": 1}}
    with pytest.raises(ParamsError, match="pretrain.scdepth.train: unknown key 'epochz'"):
        load_pretrain_settings(bad, "scdepth")
    bad["pretrain"]["common"]["height"] = 100
    with pytest.raises(ParamsError, match="pretrain.common.height"):
        load_pretrain_settings(bad, "monodepth2")
