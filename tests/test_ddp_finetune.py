"""Fine-tuning under torchrun: 2 CPU processes (gloo) keep identical Pose Managers and MLRA weights, and end
with the weights of one process trained on the same global batches."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

TESTS = Path(__file__).resolve().parent

WORKER = textwrap.dedent('''
    import faulthandler; faulthandler.dump_traceback_later(280, exit=True)   # a hang shows its stacks
    import hashlib, json, os, sys, types
    from pathlib import Path
    import numpy as np
    import torch
    from motionhint.finetune.mlra import MLRA
    from motionhint.finetune.objective import MotionHint
    from motionhint.finetune.options import AblationConfig
    from motionhint.finetune.pose_manager import PoseManager
    from motionhint.runtime import seed_everything
    from motionhint.ssmvo.data import TripletDataset
    from motionhint.ssmvo.systems import SystemConfig, build_system
    from motionhint.ssmvo.train_params import TrainConfig
    from motionhint.ssmvo.trainer import train
    from test_finetune import confident_ppnet, random_motions

    root, out, global_batch = Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3])
    rank, world = int(os.environ.get("RANK", "0")), int(os.environ.get("WORLD_SIZE", "1"))
    # double precision: in float32, Adam's first steps (about +-lr whatever a gradient's size) turn the rounding
    # of gradients that are zero up to rounding (summed in another order over two processes) into moves of
    # +-lr, 1.5 % of the distance the weights travel here; in float64 that rounding is ~1e-16 and far below
    # Adam's eps, so the two runs must agree to float64 tolerance (measured: 3e-10 of the distance travelled)
    torch.set_default_dtype(torch.float64)
    seed_everything(0)
    system = build_system("monodepth2", SystemConfig(height=64, width=64))
    # batch norm on its running statistics: a sample's numbers then do not depend on which others share its
    # batch, so a global batch split over ranks computes what the whole batch computes in one process
    for m in system.modules():
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.eval()
            m.train = types.MethodType(lambda self, mode=True: self, m)

    class Float64Triplets(TripletDataset):
        def __getitem__(self, i):
            return {k: v.double() if torch.is_tensor(v) and v.is_floating_point() else v
                    for k, v in super().__getitem__(i).items()}

    ds = Float64Triplets(root, ["00"], 64, 64, augment=True, seed=0)
    pm = PoseManager.for_dataset(ds)
    pm.set_motions(0, random_motions(39, seed=7), np.full(39, 10.0))
    mlra = MLRA(samples=4, mode="periodic", lam=1.0, lam_slope=-1.0, lam_end=-2.0, normalise=False)
    mh = MotionHint(AblationConfig(system="monodepth2", ppnet="unpaired"), pm, mlra, ppnet=confident_ppnet(),
                    unlabelled="skip", steps_per_epoch=3)
    digests = []

    def callback(batch, output, step):
        mh.step_callback(batch, output, step)
        h = hashlib.sha256()
        for k, v in sorted(pm.state_dict().items()):
            h.update(k.encode()); h.update(np.ascontiguousarray(v).tobytes())
        digests.append(h.hexdigest())

    cfg = TrainConfig(epochs=2, batch_size=global_batch // world, lr=1e-4, num_workers=0, max_steps_per_epoch=3,
                      log_every=1, disp_image_every=0, seed=0)
    hist = train(system, ds, cfg, device="cpu", progress=False, loss_hook=mh.loss_hook, step_callback=callback)
    torch.save({"weights": {k: v for k, v in system.state_dict().items()},
                "pose_manager": {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in pm.state_dict().items()}},
               out / f"world{world}-rank{rank}.pt")
    (out / f"world{world}-rank{rank}.json").write_text(json.dumps({
        "digests": digests, "mlra": mlra.weights.tolist(), "updates": mlra.updates,
        "skipped": hist["skipped_batches"], "labelled": mh.history["labelled_share"], "steps": hist["global_step"]}))
    print(f"rank {rank} of {world} done", flush=True)
''')


def _run(argv, env):
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0, (proc.stdout + proc.stderr)[-4000:]


@pytest.mark.slow
def test_fine_tuning_on_two_processes_equals_one(tmp_kitti, tmp_path):
    root = tmp_kitti(sequences={"00": 40}, size=(64, 64))
    script = tmp_path / "worker.py"
    script.write_text(WORKER)
    out = tmp_path / "out"
    out.mkdir()
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OMP_WAIT_POLICY": "PASSIVE", "PYTHONUNBUFFERED": "1",
           "MOTIONHINT_TRACKING": "0",
           "PYTHONPATH": os.pathsep.join([str(TESTS.parent / "src"), str(TESTS), os.environ.get("PYTHONPATH", "")])}
    env.pop("WORLD_SIZE", None)
    env.pop("RANK", None)
    _run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
          str(script), str(root), str(out), "4"], env)
    _run([sys.executable, str(script), str(root), str(out), "4"], env)

    r0, r1, one = (json.loads((out / f"{n}.json").read_text()) for n in ("world2-rank0", "world2-rank1",
                                                                          "world1-rank0"))
    # (a) the Pose Managers are identical on both ranks after every step, and so are the MLRA weights
    assert len(r0["digests"]) == 6 and r0["digests"] == r1["digests"]
    assert r0["mlra"] == r1["mlra"] and r0["updates"] == r1["updates"] >= 2
    assert any(0 < s < 1 for s in r0["labelled"] + r1["labelled"])         # slices with and without labels
    # (b) one process over the same global batches (the ranks' slices together are its batches)
    np.testing.assert_allclose(np.add(r0["labelled"], r1["labelled"]) / 2, one["labelled"], rtol=1e-12)
    a = torch.load(out / "world2-rank0.pt", weights_only=True)
    b = torch.load(out / "world1-rank0.pt", weights_only=True)
    # the Pose Managers hold the same predictions and losses, the MLRA weights are the same: the two runs
    # computed the same function at every step, to float rounding
    worst = max(float((a["pose_manager"][k].double() - b["pose_manager"][k].double()).abs().max())
                for k in a["pose_manager"] if a["pose_manager"][k].is_floating_point())
    assert worst < 1e-9, worst
    np.testing.assert_allclose(r0["mlra"], one["mlra"], rtol=1e-10)
    assert r0["updates"] == one["updates"] and r0["skipped"] == one["skipped"]
    # the weights: the same to float64 rounding (relative to how far they moved from the initial weights)
    from motionhint.runtime import seed_everything
    from motionhint.ssmvo.systems import SystemConfig, build_system

    torch.set_default_dtype(torch.float64)
    try:
        seed_everything(0)
        init = build_system("monodepth2", SystemConfig(height=64, width=64)).state_dict()
    finally:
        torch.set_default_dtype(torch.float32)
    keys = [k for k in a["weights"] if a["weights"][k].is_floating_point()]
    assert all(a["weights"][k].dtype == torch.float64 for k in keys)
    diff = sum(float(((a["weights"][k] - b["weights"][k]) ** 2).sum()) for k in keys) ** 0.5
    moved = sum(float(((b["weights"][k] - init[k]) ** 2).sum()) for k in keys) ** 0.5
    assert moved > 0.1 and diff < 1e-8 * moved, (diff, moved)


@pytest.mark.slow
def test_finetune_stage_under_torchrun(tmp_kitti, tmp_path):
    """``torchrun --nproc_per_node 2 stages/finetune.py``: rank 0 writes the row's outputs, every rank trains."""
    import yaml
    from test_finetune import H, W, _write_pretrained_and_ppnet

    root = tmp_kitti({"00": 30, "09": 6}, size=(H, W))
    pre, ppn = _write_pretrained_and_ppnet(tmp_path, "monodepth2")
    params = {
        "seed": 3, "device": "cpu", "num_threads": 1,
        "dataset": {"root": str(root), "train_sequences": ["00"], "test_sequences": ["09"]},
        "finetune": {"train": {"epochs": 1, "max_steps_per_epoch": 2, "batch_size": 2, "lr": 1e-4},
                     "mlra_samples": 4, "predict_batch": 4, "unlabelled": "skip"},
        "ablations": {"md-unpaired": {"system": "monodepth2", "ppnet": "unpaired", "threshold": 0.825}},
    }
    pfile = tmp_path / "params.yaml"
    pfile.write_text(yaml.safe_dump(params))
    out = tmp_path / "models" / "finetune"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OMP_WAIT_POLICY": "PASSIVE", "MOTIONHINT_TRACKING": "0",
           "PYTHONPATH": os.pathsep.join([str(TESTS.parent / "src"), os.environ.get("PYTHONPATH", "")])}
    env.pop("WORLD_SIZE", None)
    env.pop("RANK", None)
    fills = tmp_path / "models" / "fill"
    _run([sys.executable, str(TESTS.parent / "stages" / "fill.py"), "--system", "monodepth2", "--params", str(pfile),
          "--pretrain", str(pre), "--out", str(fills)], env)
    _run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
          str(TESTS.parent / "stages" / "finetune.py"), "--ablation", "md-unpaired", "--params", str(pfile),
          "--pretrain", str(pre), "--ppnet", str(ppn), "--out", str(out),
          "--resume-root", str(tmp_path / "models" / ".resume"), "--fill", str(fills),
          "--metrics", str(tmp_path / "metrics"), "--no-progress"], env)
    summary = json.loads((out / "md-unpaired" / "summary.json").read_text())
    hist = json.loads((out / "md-unpaired" / "train_history.json").read_text())
    assert summary["global_step"] == 2 and hist["world_size"] == 2 and hist["ranks_agree"] is True
    assert (out / "md-unpaired" / "trajectories" / "09.txt").is_file()
    assert not any((tmp_path / "models" / ".resume").iterdir())
