"""The paper profile as the authors ran it: skipped unlabelled batches, MLRA's schedule, starting models,
the "w/o pose centralization" inputs and the resolved profile against docs/paper-profile.md."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from motionhint.finetune.mlra import MLRA
from motionhint.finetune.objective import MotionHint
from motionhint.finetune.options import AblationConfig
from motionhint.finetune.pose_manager import PoseManager

ROOT = Path(__file__).resolve().parents[1]
S = 64


@pytest.fixture(autouse=True)
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


class Recorder:
    """A tracker with the stage-run API that keeps what it is given."""

    def __init__(self):
        self.metrics = []

    def log_metrics(self, metrics, step=None):
        self.metrics.append((step, dict(metrics)))

    def log_image(self, image, name):
        pass


def _system(name="monodepth2", seed=0, size=(S, S)):
    from motionhint.runtime import seed_everything
    from motionhint.ssmvo.systems import SystemConfig, build_system

    seed_everything(seed)
    return build_system(name, SystemConfig(height=size[0], width=size[1]))


# --------------------------------------------------------------------------------------------------------------
# item 3: a batch without any label takes no optimizer step
# --------------------------------------------------------------------------------------------------------------

def test_trainer_skips_the_step_of_a_batch_the_hook_drops(tmp_kitti):
    from motionhint.ssmvo.data import TripletDataset
    from motionhint.ssmvo.train_params import TrainConfig
    from motionhint.ssmvo.trainer import train

    root = tmp_kitti(sequences={"00": 4, "01": 4}, size=(S, 2 * S))
    ds = TripletDataset(root, ["00", "01"], S, S, augment=False, seed=0)
    system = _system()
    after_first: dict = {}

    def hook(batch, output, step):
        return (output.loss if step == 0 else None), {"labelled_share": 1.0 if step == 0 else 0.0}

    def callback(batch, output, step):
        if step == 0:
            after_first.update({k: v.detach().clone() for k, v in system.named_parameters()})

    rec = Recorder()
    cfg = TrainConfig(epochs=2, batch_size=2, lr=1e-3, num_workers=0, log_every=1, disp_image_every=0, seed=0)
    hist = train(system, ds, cfg, device="cpu", tracker=rec, loss_hook=hook, step_callback=callback,
                 progress=False)
    assert hist["global_step"] == 4 and hist["skipped_batches"] == 3
    # Adam took one step: with a step on the second batch its momentum would have moved every weight again
    # (the batch-norm statistics follow every forward pass in training mode, as in the authors' code)
    changed = [k for k, v in system.named_parameters() if not torch.equal(v.detach(), after_first[k])]
    assert not changed, changed[:3]
    assert not math.isnan(hist["loss"][0]) and all(math.isnan(v) for v in hist["loss"][1:])
    assert [e["skipped_batches"] for e in hist["epochs"]] == [1, 2]
    assert hist["epochs"][0]["loss"] == pytest.approx(hist["loss"][0]) and hist["epochs"][1]["loss"] is None
    logged = {step: m for step, m in rec.metrics if "train/skipped" in m}
    assert [logged[s]["train/skipped"] for s in (1, 2, 3, 4)] == [0.0, 1.0, 1.0, 1.0]
    assert [m["epoch/skipped_batches"] for _, m in rec.metrics if "epoch/skipped_batches" in m] == [1, 2]


def test_skip_mode_drops_a_batch_without_labels(tmp_kitti):
    from test_finetune import confident_ppnet, random_motions, tiny_batch

    root = tmp_kitti({"00": 30}, size=(S, S))
    system = _system(size=(S, S))
    pm = PoseManager({(0, 2): 30})
    pm.set_motions(0, random_motions(29, seed=7), np.full(29, 1.0))
    row = AblationConfig(system="monodepth2", ppnet="unpaired")
    mlra = MLRA(samples=4)
    mh = MotionHint(row, pm, mlra, ppnet=confident_ppnet(), unlabelled="skip")
    early = tiny_batch(root, [5, 6])                 # targets 5..7: no 20-frame window, no label
    total, logs = mh.loss_hook(early, system(early), 0)
    assert total is None and logs["labelled_pairs"] == 0
    assert mlra._count == 0                           # MLRA saw no sample
    late = tiny_batch(root, [22, 23])
    total, logs = mh.loss_hook(late, system(late), 1)
    assert torch.is_tensor(total) and logs["labelled_share"] == 1.0
    assert mh.history["skipped"] == [True, False] and mh.summary()["skipped_batches"] == 1
    # keep: the same unlabelled batch keeps its original loss and takes its step
    keep = MotionHint(row, pm, MLRA(samples=4), ppnet=confident_ppnet(), unlabelled="keep")
    out = system(early)
    total, _ = keep.loss_hook(early, out, 0)
    torch.testing.assert_close(total, 0.5 * out.loss)


def test_skip_mode_uses_the_mean_of_the_labelled_samples_own_losses_in_every_batch(tmp_kitti):
    """One definition of L_origin with ``unlabelled: skip``: the mean of the labelled samples' own losses (the
    authors' get_total_loss), for a fully labelled batch as for a partly labelled one. SC-Depth's batch-pooled
    masked means differ from it; MonoDepth2's pooled loss is the same mean."""
    from test_finetune import confident_ppnet, random_motions, tiny_batch

    root = tmp_kitti({"00": 30}, size=(S, S))
    pm = PoseManager({(0, 2): 30})
    pm.set_motions(0, random_motions(29, seed=7), np.full(29, 1.0))
    row = AblationConfig(system="scdepth", ppnet="unpaired")
    full = tiny_batch(root, [22, 23, 25])                 # every sample has a label
    part = tiny_batch(root, [5, 22, 25])                  # the first has none
    for batch in (full, part):            # a standing camera in the last sample: SC-Depth's auto-mask keeps few
        for key in ("images", "images_aug"):                # of its pixels, so its valid-pixel count differs
            batch[key][2] = batch[key][2, 1:2].expand(3, -1, -1, -1).clone()
    for name in ("scdepth", "monodepth2"):      # MonoDepth2's pooled loss is the same mean, SC-Depth's is not
        system = _system(name, size=(S, S))
        for batch, labelled in ((full, [0, 1, 2]), (part, [1, 2])):
            mh = MotionHint(row, pm, MLRA(samples=1000), ppnet=confident_ppnet(), unlabelled="skip")
            out = system(batch)
            total, logs = mh.loss_hook(batch, out, 0)
            own = float(out.sample_losses[labelled].detach().mean())
            assert logs["loss_origin"] == pytest.approx(own, rel=1e-6), name
            assert float(total.detach()) == pytest.approx(0.5 * own + 0.5 * logs["loss_motion"], rel=1e-6)
            if name == "scdepth" and len(labelled) == 3:     # the pooled loss is another number there
                pooled = float(out.loss.detach())
                assert abs(pooled - own) > 1e-3 * own, (pooled, own)


def test_authors_convention_compares_the_next_pair_as_matrices():
    from motionhint import geometry as geo
    from motionhint.finetune.pseudo_labels import invert_motions, pair_errors, pair_errors_authors

    rng = np.random.default_rng(3)
    L = np.zeros((5, 6))
    L[:, 2] = 1.0 + 0.1 * rng.standard_normal(5)
    L[:, :2] = 0.05 * rng.standard_normal((5, 2))
    L[:, 3:] = 0.03 * rng.standard_normal((5, 3))
    P = L + 0.01 * rng.standard_normal((5, 6))
    inv = lambda v: geo.se3_to_vec(geo.invert_se3(geo.vec_to_se3(v)))          # noqa: E731
    Lt, Pt = torch.tensor(L), torch.tensor(P, requires_grad=True)
    np.testing.assert_allclose(invert_motions(Pt).detach().numpy(), inv(P), atol=1e-12)
    c, gate = torch.full((5,), 0.9, dtype=torch.float64), torch.tensor([True, True, False, True, True])
    theirs = pair_errors_authors(Lt, Pt, c, gate)
    expect = np.where(gate.numpy(), 0.9 * np.linalg.norm(inv(L) - inv(P), axis=1), 0.0)
    np.testing.assert_allclose(theirs.detach().numpy(), expect, rtol=1e-10)
    ours = pair_errors(Lt, Pt, c, gate).detach().numpy()
    assert not np.allclose(ours, expect, rtol=1e-6)                 # the translations differ (second order)
    # the rotation parts are the same in both conventions
    np.testing.assert_allclose(np.linalg.norm(inv(L)[:, 3:] - inv(P)[:, 3:], axis=1),
                               np.linalg.norm(L[:, 3:] - P[:, 3:], axis=1), rtol=1e-10)
    theirs.sum().backward()
    assert torch.isfinite(Pt.grad).all() and Pt.grad[2].abs().sum() == 0


def test_motion_hint_uses_the_authors_convention_for_the_next_pair_only(tmp_kitti):
    from test_finetune import confident_ppnet, random_motions, tiny_batch

    from motionhint.finetune.pseudo_labels import invert_motions

    root = tmp_kitti({"00": 30}, size=(S, S))
    system = _system(size=(S, S))
    pm = PoseManager({(0, 2): 30})
    pm.set_motions(0, random_motions(29, seed=7), np.full(29, 1.0))
    row = AblationConfig(system="monodepth2", ppnet="unpaired")
    batch = tiny_batch(root, [22, 25])
    out = system(batch)
    res = {}
    for conv in ("project", "authors"):
        mh = MotionHint(row, pm, MLRA(samples=1000), ppnet=confident_ppnet(), motion_convention=conv)
        res[conv] = mh.loss_hook(batch, out, 0)[1]["loss_motion"]
        label, conf, valid = mh.labels(np.array([0, 0, 0, 0]), np.array([22, 25, 23, 26]))
    assert valid.all()
    lab = torch.tensor(label, dtype=out.rel_prev.dtype)
    c = torch.tensor(conf, dtype=out.rel_prev.dtype)
    prev = c[:2] * torch.linalg.vector_norm(lab[:2] - out.rel_prev, dim=1)
    nxt = c[2:] * torch.linalg.vector_norm(invert_motions(lab[2:]) - invert_motions(out.rel_next), dim=1)
    sw = out.source_weights
    expect = float((sw[:, 0] * prev + sw[:, 1] * nxt).mean())
    assert res["authors"] == pytest.approx(expect, rel=1e-5) and res["authors"] != res["project"]
    with pytest.raises(ValueError, match="motion_convention"):
        MotionHint(row, pm, MLRA(), ppnet=confident_ppnet(), motion_convention="inverse")


# --------------------------------------------------------------------------------------------------------------
# item 4: MLRA as the authors' scripts run it
# --------------------------------------------------------------------------------------------------------------

class AuthorsRule:
    """A transcription of the authors' re-balancing (``multilossmanager.py`` with ``trainer.py``'s epoch loop,
    ``--update_once`` off): a buffer of per-sample losses of the labelled samples, re-balanced once it holds
    ``period`` samples; lambda ``max(start + slope * epoch, end)``; no normalisation."""

    def __init__(self, period, start=1.0, slope=-1.0, end=-2.0, once=False):
        self.period, self.start, self.slope, self.end, self.once = period, start, slope, end, once
        self.w = [0.5, 0.5]
        self.buffer = []
        self.initialised = False
        self.prev_total = None
        self.prev_loss = None

    def batch(self, origin, motion, epoch):
        """One batch's per-sample losses of its labelled samples (lists of equal length)."""
        for a, b in zip(origin, motion):
            self.buffer.append((a, b))
        if len(self.buffer) < self.period:
            return
        k = len(self.buffer)
        mean = [sum(r[0] for r in self.buffer) / k, sum(r[1] for r in self.buffer) / k]
        total = self.w[0] * mean[0] + self.w[1] * mean[1]
        lam = max(self.start + epoch * self.slope, self.end)
        if not self.initialised:
            self.w = [total * self.w[i] / mean[i] for i in range(2)]
            self.initialised = True
            self.prev_total = self.w[0] * mean[0] + self.w[1] * mean[1]
            self.prev_loss = mean
        elif not self.once:
            if self.prev_total > 0:
                for i in range(2):
                    term = 1 + lam * ((total / self.prev_total) * (self.prev_loss[i] / mean[i]) - 1)
                    self.w[i] = self.w[i] * min(max(term, 0.5), 2.0)
            self.prev_total = self.w[0] * mean[0] + self.w[1] * mean[1]
            self.prev_loss = mean
        self.buffer = []


def recorded_sequence():
    """Per-batch losses of the labelled samples over 5 epochs of 30 batches of 12 (0-12 labelled a batch):
    the photometric loss falls slowly, the motion loss fast and then rises, with jumps that hit both clips."""
    rng = np.random.default_rng(20220523)
    out = []
    for epoch in range(5):
        for b in range(30):
            t = epoch * 30 + b
            n = int(rng.integers(0, 13))
            origin = (0.13 - 0.0002 * t) * (1 + 0.05 * rng.standard_normal(n))
            motion = (0.02 * math.exp(-t / 25) + 0.001 + 0.0001 * max(0, t - 90)) * rng.uniform(0.2, 3.0, n)
            if t in (12, 13, 100, 101):
                motion = motion * 30.0                  # a burst of bad labels
            out.append((epoch, origin.tolist(), motion.tolist()))
    return out


def test_mlra_replays_the_authors_rule():
    from motionhint.config import from_dict
    from motionhint.finetune.options import FinetuneConfig

    cfg = from_dict(FinetuneConfig, {"mlra_samples": 50, "mlra_mode": "periodic", "mlra_lambda": 1.0,
                                     "mlra_lambda_slope": -1.0, "mlra_lambda_end": -2.0, "mlra_normalise": False},
                    "finetune")
    ours = cfg.make_mlra(AblationConfig(system="monodepth2", ppnet="unpaired"))
    ref = AuthorsRule(50)
    trace_ours, trace_ref = [], []
    for epoch, origin, motion in recorded_sequence():
        ref.batch(origin, motion, epoch)
        if origin:       # a batch without labelled samples is skipped: MLRA does not see it
            ours.observe([float(np.mean(origin)), float(np.mean(motion))], len(origin), epoch=epoch)
        trace_ours.append(ours.weights.tolist())
        trace_ref.append(list(ref.w))
    np.testing.assert_allclose(trace_ours, trace_ref, rtol=1e-12, atol=0)
    lambdas = [e["lambda"] for e in ours.history]
    assert ours.updates == len(ours.history) >= 12
    assert sorted(set(lambdas)) == [-2.0, -1.0, 0.0, 1.0]        # every stage of the schedule was exercised
    # not renormalised: the weights no longer sum to 1, and the clip bounded some factors at 0.5 and 2
    assert abs(sum(ours.weights) - 1.0) > 1e-3
    ratios = [np.asarray(e["after"]) / np.asarray(e["before"]) for e in ours.history[1:]]
    assert any(np.isclose(r, 2.0).any() for r in ratios) and any(np.isclose(r, 0.5).any() for r in ratios)
    # the first update equalises the weighted losses
    first = ours.history[0]
    assert math.isclose(first["after"][0] * first["means"][0], first["after"][1] * first["means"][1], rel_tol=1e-12)
    # once (the paper's text) is the authors' --update_once: the equalising update and nothing after it
    once = MLRA(samples=50, mode="once", normalise=False)
    ref_once = AuthorsRule(50, once=True)
    for epoch, origin, motion in recorded_sequence():
        ref_once.batch(origin, motion, epoch)
        if origin:
            once.observe([float(np.mean(origin)), float(np.mean(motion))], len(origin), epoch=epoch)
    np.testing.assert_allclose(once.weights, ref_once.w, rtol=1e-12)
    assert once.updates == 1


def test_motion_hint_gives_mlra_the_epoch_of_each_step(tmp_kitti):
    from test_finetune import confident_ppnet, random_motions, tiny_batch

    root = tmp_kitti({"00": 30}, size=(S, S))
    system = _system(size=(S, S))
    pm = PoseManager({(0, 2): 30})
    pm.set_motions(0, random_motions(29, seed=7), np.full(29, 1.0))
    mlra = MLRA(samples=2, mode="periodic", lam=1.0, lam_slope=-1.0, lam_end=-2.0, normalise=False)
    mh = MotionHint(AblationConfig(system="monodepth2", ppnet="unpaired"), pm, mlra, ppnet=confident_ppnet(),
                    unlabelled="skip", steps_per_epoch=2)
    batch = tiny_batch(root, [22, 23])
    for step in range(8):
        mh.loss_hook(batch, system(batch), step)
    assert [e["epoch"] for e in mlra.history] == [0, 0, 1, 1, 2, 2, 3, 3]
    assert [e["lambda"] for e in mlra.history] == [1.0, 1.0, 0.0, 0.0, -1.0, -1.0, -2.0, -2.0]


# --------------------------------------------------------------------------------------------------------------
# item 2: starting models -- with init_from and init_epochs 0 the published weights are imported unchanged
# --------------------------------------------------------------------------------------------------------------

PUBLISHED_FILES = {"monodepth2": ["encoder.pth", "depth.pth", "pose_encoder.pth", "pose.pth"],
                   "scdepth": ["dispnet_model_best.pth.tar", "exp_pose_model_best.pth.tar"]}


def _tensors(obj, prefix=""):
    """Every tensor of a (nested) checkpoint object, by dotted key."""
    out = {}
    if torch.is_tensor(obj):
        out[prefix] = obj
    elif isinstance(obj, dict):
        for k, v in obj.items():
            out.update(_tensors(v, f"{prefix}.{k}" if prefix else str(k)))
    return out


@pytest.mark.slow
@pytest.mark.parametrize("name", ["monodepth2", "scdepth"])
def test_pretrain_imports_published_weights_unchanged(tmp_kitti, tmp_path, name):
    import json
    import subprocess
    import sys

    import yaml
    from test_inference import _project

    proj = _project(tmp_kitti, tmp_path)
    published = tmp_path / "published"
    _system(name, seed=11).save(published)
    (published / "system.json").unlink()              # a published folder has only the native files
    params = yaml.safe_load((proj / "params.yaml").read_text())
    params["pretrain"]["common"]["init_epochs"] = 0
    params["pretrain"][name]["init_from"] = str(published)
    (proj / "params.yaml").write_text(yaml.safe_dump(params))
    env = {**__import__("os").environ, "MOTIONHINT_TRACKING": "0", "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, str(ROOT / "stages" / "pretrain.py"), "--system", name, "--no-progress"],
                          cwd=proj, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    model = proj / "models" / "pretrain" / name
    for f in PUBLISHED_FILES[name]:
        a = _tensors(torch.load(published / f, weights_only=True))
        b = _tensors(torch.load(model / f, weights_only=True))
        assert a.keys() == b.keys() and a
        assert not [k for k in a if not torch.equal(a[k], b[k])], f
    m = json.loads((proj / "metrics" / "pretrain" / f"{name}.json").read_text())
    assert m["steps"] == 0 and m["epochs"] == 0 and m["imported"] is True and m["init_from"] == str(published)
    assert (model / "trajectories" / "09.txt").is_file() and "abs_rel" in m["depth"]["mean"]   # evaluated
    # without init_from, init_epochs does not apply: the system trains its epochs
    from motionhint.ssmvo.train_params import load_pretrain_settings

    params["pretrain"][name]["init_from"] = ""
    assert load_pretrain_settings(params, name).train.epochs == 1


def test_baseline_rows_train_the_baseline_length():
    from motionhint.config import from_dict
    from motionhint.errors import ParamsError
    from motionhint.finetune.options import FinetuneConfig

    cfg = from_dict(FinetuneConfig, {"train": {"epochs": 20, "lr": 1e-7, "lr_milestones": [14]},
                                     "baseline_train": {"epochs": 80, "lr_milestones": [14, 29, 44, 59, 74]}},
                    "finetune")
    row, base = cfg.train_config(0), cfg.train_config(0, baseline=True)
    assert (row.epochs, row.lr, row.lr_milestones) == (20, 1e-7, [14])
    assert (base.epochs, base.lr, base.lr_milestones) == (80, 1e-7, [14, 29, 44, 59, 74])
    assert cfg.resolved(0, baseline=True)["train"]["epochs"] == 80 and cfg.resolved(0)["train"]["epochs"] == 20
    with pytest.raises(ParamsError, match=r"finetune\.baseline_train: unknown key 'epoch'"):
        from_dict(FinetuneConfig, {"baseline_train": {"epoch": 80}}, "finetune")
    with pytest.raises(ParamsError, match=r"finetune\.baseline_train\.seed"):
        from_dict(FinetuneConfig, {"baseline_train": {"seed": 1}}, "finetune")


# --------------------------------------------------------------------------------------------------------------
# item 1: "w/o pose centralization" feeds PPnet the poses measured from the start of the sequence
# --------------------------------------------------------------------------------------------------------------

class RecordingPPNet(torch.nn.Module):
    """A real PPNet that keeps the poses it was given."""

    def __init__(self):
        super().__init__()
        from motionhint.ppnet.model import PPNet

        torch.manual_seed(0)
        self.net = PPNet()
        self.seq_len = self.net.seq_len
        self.seen = []

    def forward(self, poses):
        self.seen.append(poses.detach().clone())
        return self.net(poses)


def test_training_windows_without_centralization_start_at_the_sequence_start():
    from test_ppnet import car_poses

    from motionhint import geometry as geo
    from motionhint.ppnet.labels import centralize_mode
    from motionhint.ppnet.windows import Segment, make_windows

    G = car_poses(80, seed=5)
    G = np.linalg.inv(G[7])[None] @ G                 # frame 0 is not the identity
    seg = Segment("s", "00", G)
    start = make_windows([seg], 20, centralize=False)
    first = make_windows([seg], 20, centralize="first")
    middle = make_windows([seg], 20, centralize=True)
    for s in (0, 13, len(start) - 1):
        from0 = np.linalg.inv(G[0]) @ G[s: s + 21]
        np.testing.assert_allclose(start.inputs[s], geo.se3_to_vec(from0[:20]), atol=1e-9)
        np.testing.assert_allclose(start.targets[s], geo.se3_to_vec(from0[20]), atol=1e-9)
        np.testing.assert_allclose(start.refs[s], G[0])
        from_s = np.linalg.inv(G[s]) @ G[s: s + 21]
        np.testing.assert_allclose(first.inputs[s], geo.se3_to_vec(from_s[:20]), atol=1e-9)
        np.testing.assert_allclose(middle.inputs[s, 10], 0.0, atol=1e-12)
    # the start form grows with the distance travelled; the first-frame form stays bounded
    assert np.abs(start.inputs[-1, :, 2]).max() > 3 * np.abs(first.inputs[-1, :, 2]).max()
    assert centralize_mode(False) == "start" and centralize_mode(True) == "middle"
    with pytest.raises(ValueError, match="true or false"):
        centralize_mode("none")


def test_pseudo_label_from_the_sequence_start_recovers_constant_velocity():
    from motionhint import geometry as geo
    from motionhint.ppnet.labels import pseudo_label
    from motionhint.ppnet.model import PPNet

    v = np.array([0.05, -0.01, 1.2, 0.003, 0.04, -0.002])
    rel = torch.tensor(np.tile(v, (2, 19, 1)))
    k = np.array([3, 40])                                      # the windows start at frames 3 and 40
    step = geo.vec_to_se3(v)
    origin = np.stack([np.linalg.matrix_power(step, int(i)) for i in k])
    model = PPNet().double()
    for target_k in k:
        with torch.no_grad():
            for head in (model.fn_mean, model.fn_variance):
                head.weight.zero_()
            model.fn_mean.bias.copy_(torch.tensor(geo.se3_to_vec(np.linalg.matrix_power(step, int(target_k) + 20))))
            model.fn_variance.bias.fill_(-8.0)
            label, _ = pseudo_label(model, rel, centralize="start", origin=torch.tensor(origin))
        row = int(np.flatnonzero(k == target_k)[0])
        np.testing.assert_allclose(label[row].numpy(), v, atol=1e-8)


@pytest.mark.parametrize("mode", [False, "first", True])
def test_fine_tuning_feeds_ppnet_the_training_form(mode):
    """The poses PPnet gets in fine-tuning (from the Pose Manager's motions) are those of its training windows
    cut from the same trajectory: measured from the sequence start (false), from the window's first frame
    (first) or centred (true)."""
    from test_ppnet import car_poses

    from motionhint import geometry as geo
    from motionhint.ppnet.windows import Segment, make_windows

    n = 90
    G = car_poses(n, seed=9)
    pm = PoseManager({(4, 2): n})
    pm.set_motions(4, geo.se3_to_vec(geo.absolute_to_relative(G)))
    net = RecordingPPNet()
    mh = MotionHint(AblationConfig(system="monodepth2", ppnet="x"), pm, MLRA(), ppnet=net, centralize=mode)
    targets = np.array([20, 47, 89])
    _, _, valid = mh.labels(np.array([4, 4, 4]), targets)
    assert valid.all()
    fed = net.seen[-1].double().numpy()
    ws = make_windows([Segment("s", "04", G)], 20, centralize=mode)
    np.testing.assert_allclose(fed, ws.inputs[targets - 20], rtol=1e-4, atol=2e-3)
    if mode is False:
        assert np.abs(fed[2, -1, 2]) > 50                      # ~ the distance driven since frame 0
    # a gap in the chain before the window invalidates the start form only
    pm2 = PoseManager({(4, 2): n})
    pm2.load_state_dict({**pm.state_dict(), "4_2_filled": np.arange(n) != 5})     # entry 5 never written
    mh2 = MotionHint(AblationConfig(system="monodepth2", ppnet="x"), pm2, MLRA(), ppnet=RecordingPPNet(),
                     centralize=mode)
    _, _, valid2 = mh2.labels(np.array([4]), np.array([47]))
    assert bool(valid2[0]) is (mode is not False)


# --------------------------------------------------------------------------------------------------------------
# item 5: the paper profile resolves to the numbers docs/paper-profile.md cites
# --------------------------------------------------------------------------------------------------------------

def documented_values() -> dict:
    """``{key: value}`` of the table under "## Values" in docs/paper-profile.md (values as YAML)."""
    import yaml

    text = (ROOT / "docs" / "paper-profile.md").read_text(encoding="utf-8")
    section = text.split("## Values", 1)[1].split("\n## ", 1)[0]
    rows = {}
    for line in section.splitlines():
        if not line.startswith("| `"):
            continue
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        key, value, source = cells[0].strip("`"), cells[1].strip("`"), cells[2]
        assert key not in rows, f"{key} listed twice"
        assert source, f"{key}: no source cited"
        rows[key] = yaml.safe_load(value)
    return rows


def resolved_paper_values(params: dict) -> dict:
    """Every value the table lists, resolved from ``params`` by the parsers the stages use."""
    import inspect

    from motionhint.config import from_dict, get_section, to_dict
    from motionhint.finetune.options import FinetuneConfig
    from motionhint.ppnet.labels import centralize_mode, centre_index
    from motionhint.ppnet.params import parse_ppnet_params
    from motionhint.ssmvo.data import TripletDataset
    from motionhint.ssmvo.train_params import PretrainCommon, load_pretrain_settings

    from motionhint.shared_params import shared_params
    from motionhint.splits import intrinsics_mode

    ds = shared_params(params, "dataset").dataset
    out = {"dataset.train_sequences": params["dataset"]["train_sequences"],
           "dataset.test_sequences": params["dataset"]["test_sequences"],
           "dataset.frame_ids": list(inspect.signature(TripletDataset).parameters["frame_ids"].default),
           "dataset.split_file": ds.split_file}
    for name in ("monodepth2", "scdepth"):
        out[f"dataset.intrinsics.{name}"] = intrinsics_mode(ds.intrinsics, name)
    for name in ("monodepth2", "scdepth"):
        st = load_pretrain_settings(params, name)
        out[f"pretrain.{name}.height"], out[f"pretrain.{name}.width"] = st.height, st.width
        for k, v in to_dict(st.train).items():
            out[f"pretrain.{name}.train.{k}"] = v
        for k, v in to_dict(st.model.resolved(name)).items():
            out[f"pretrain.{name}.model.{k}"] = v
    out["pretrain.common.init_epochs"] = from_dict(PretrainCommon, get_section(params, "pretrain.common"),
                                                   "pretrain.common").init_epochs
    ft = from_dict(FinetuneConfig, params["finetune"], "finetune")
    for k, v in to_dict(ft).items():
        if k not in ("train", "baseline_train"):
            out[f"finetune.{k}"] = v
    for k, v in to_dict(ft.train_config(params["seed"])).items():
        out[f"finetune.train.{k}"] = v
    for k, v in to_dict(ft.train_config(params["seed"], baseline=True)).items():
        out[f"finetune.baseline.train.{k}"] = v
    pp = parse_ppnet_params(params["ppnet"])
    for row, spec in params["ablations"].items():
        ab = from_dict(AblationConfig, spec, f"ablations.{row}")
        out[f"ablations.{row}.threshold"] = ab.threshold
        if ab.uses_ppnet:                        # a row without PPnet labels has no PPnet reference frame
            out[f"ablations.{row}.centralize"] = centralize_mode(pp.variants[ab.ppnet].centralize)
    for k, v in to_dict(pp.model).items():
        out[f"ppnet.model.{k}"] = v
    for k, v in to_dict(pp.train).items():
        out[f"ppnet.train.{k}"] = list(v) if isinstance(v, tuple) else v
    out["ppnet.centre_index"] = centre_index(pp.model.seq_len, pp.variants["unpaired"].centralize)
    for name, variant in pp.variants.items():
        out[f"ppnet.variants.{name}.sequences"] = [s for e in variant.setup for s in e.sequences]
    return out


def test_paper_profile_resolves_to_the_documented_numbers(tmp_path):
    from motionhint.config import load_params
    from motionhint.profiles import apply_profile

    target = tmp_path / "params.yaml"
    apply_profile(ROOT, "paper", ROOT / "params.yaml", target)
    resolved = resolved_paper_values(load_params(target))
    table = documented_values()
    # what the issue names must be in the table (image sizes, batch, epochs, lr and its step, thresholds, MLRA,
    # fill, unlabelled, frame ids, SSIM, smoothness, scales, PPnet's length and centre)
    required = {"pretrain.monodepth2.height", "pretrain.monodepth2.width", "pretrain.scdepth.height",
                "pretrain.scdepth.width", "finetune.train.batch_size", "finetune.train.epochs", "finetune.train.lr",
                "finetune.train.lr_milestones", "finetune.baseline.train.epochs",
                "ablations.monodepth2-ground_truth.threshold", "ablations.monodepth2-paired.threshold",
                "ablations.monodepth2-unpaired.threshold", "finetune.mlra_samples", "finetune.mlra_mode",
                "finetune.mlra_lambda", "finetune.mlra_lambda_slope", "finetune.mlra_lambda_end",
                "finetune.mlra_normalise", "finetune.fill", "finetune.unlabelled", "dataset.frame_ids",
                "pretrain.monodepth2.model.ssim_weight", "pretrain.monodepth2.model.smoothness_weight",
                "pretrain.monodepth2.model.scales", "ppnet.model.seq_len", "ppnet.centre_index",
                "pretrain.common.init_epochs", "ablations.monodepth2-no_centralization.centralize",
                "dataset.split_file", "dataset.intrinsics.monodepth2", "dataset.intrinsics.scdepth",
                "finetune.motion_convention"}
    assert not required - set(table), f"missing from docs/paper-profile.md: {sorted(required - set(table))}"
    unknown = sorted(set(table) - set(resolved))
    assert not unknown, f"docs/paper-profile.md lists keys nothing resolves: {unknown}"
    wrong = {k: (resolved[k], v) for k, v in table.items()
             if not (resolved[k] == pytest.approx(v) if isinstance(v, float) else resolved[k] == v)}
    assert not wrong, f"resolved vs documented: {wrong}"
    # and the profile is not the default: the same check on params.yaml as committed fails
    default = resolved_paper_values(load_params(ROOT / "params.yaml"))
    assert default["finetune.train.lr"] != table["finetune.train.lr"]
    # the default trains on every frame of camera 2 with each sequence's calib.txt
    assert default["dataset.split_file"] is None and default["dataset.intrinsics.monodepth2"] == "calib"


# --------------------------------------------------------------------------------------------------------------
# bench/gpu_check.py without a GPU: it says so and exits 0 without figures
# --------------------------------------------------------------------------------------------------------------

@pytest.mark.slow
@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA: the check would really run")
def test_gpu_check_without_cuda_says_so():
    import json
    import os
    import subprocess
    import sys

    env = {**os.environ, "PYTHONPATH": str(ROOT / "src"), "MOTIONHINT_TRACKING": "0"}
    proc = subprocess.run([sys.executable, str(ROOT / "bench" / "gpu_check.py")], capture_output=True, text=True,
                          timeout=120, env=env)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "no CUDA device" in proc.stderr
    last = json.loads(proc.stdout.strip().splitlines()[-1])
    assert last["cuda"] is False and last["ran"] is False and "throughput" not in last and "stages" not in last
