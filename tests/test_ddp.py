"""Multi-process training: torchrun with 2 CPU processes (gloo) on a tiny dataset."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import pytest
import torch

WORKER = textwrap.dedent('''
    import faulthandler; faulthandler.dump_traceback_later(200, exit=True)   # a hang shows its stacks
    import os, sys
    from pathlib import Path
    import torch
    from motionhint.runtime import seed_everything
    from motionhint.ssmvo.data import TripletDataset
    from motionhint.ssmvo.systems import SystemConfig, build_system
    from motionhint.ssmvo.train_params import TrainConfig
    from motionhint.ssmvo.trainer import train

    def say(line):          # one write a line: the two ranks share the pipe, and print() writes the newline apart
        sys.stdout.write(line + "\\n")
        sys.stdout.flush()

    root, out = Path(sys.argv[1]), Path(sys.argv[2])
    rank = int(os.environ["RANK"])
    seed_everything(rank)                     # different initial weights per rank: DDP must broadcast rank 0's
    system = build_system("monodepth2", SystemConfig(height=64, width=64))
    ds = TripletDataset(root, ["00", "01"], 64, 64, augment=True, seed=0)
    cfg = TrainConfig(epochs=1, batch_size=1, lr=1e-3, num_workers=0, max_steps_per_epoch=2, log_every=1, seed=0)
    hist = train(system, ds, cfg, out_dir=out / "model", resume_dir=out / "resume", device="cpu",
                 progress=False, step_callback=lambda b, o, s: say(f"rank {rank} step {s} frames "
                                                                f"{b['sequence'].tolist()}:{b['frame'].tolist()}"))
    torch.save({k: v for k, v in system.state_dict().items()}, out / f"rank{rank}.pt")
    say(f"rank {rank} done: steps {hist['global_step']} world {hist['world_size']} "
        f"agree {hist.get('ranks_agree')}")
''')


@pytest.mark.slow
def test_torchrun_two_cpu_processes(tmp_kitti, tmp_path):
    root = tmp_kitti(sequences={"00": 4, "01": 4}, size=(64, 128))
    script = tmp_path / "worker.py"
    script.write_text(WORKER)
    out = tmp_path / "out"
    out.mkdir()
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OMP_WAIT_POLICY": "PASSIVE", "PYTHONUNBUFFERED": "1"}
    env.pop("WORLD_SIZE", None)
    proc = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
         str(script), str(root), str(out)],
        capture_output=True, text=True, timeout=240, env=env)
    log = proc.stdout + proc.stderr
    assert proc.returncode == 0, log[-4000:]
    assert "rank 0 done: steps 2 world 2 agree True" in log and "rank 1 done: steps 2 world 2 agree True" in log

    # the ranks saw disjoint samples (2 steps x 2 ranks x batch 1 = all 4 samples once)
    seen = sorted(line.split("frames ")[1] for line in log.splitlines() if " step " in line and "frames" in line)
    assert len(seen) == 4 and len(set(seen)) == 4, seen
    # identical weights on both ranks (rank 1 started from other weights: DDP broadcast rank 0's)
    a = torch.load(out / "rank0.pt", weights_only=True)
    b = torch.load(out / "rank1.pt", weights_only=True)
    assert a.keys() == b.keys()
    differ = [k for k in a if not torch.equal(a[k], b[k])]
    assert not differ, differ[:5]
    # only rank 0 wrote the model and the checkpoint
    assert (out / "model" / "encoder.pth").is_file() and (out / "resume" / "last.pt").is_file()
    ck = torch.load(out / "resume" / "last.pt", weights_only=True)
    assert ck["global_step"] == 2 and ck["history"]["world_size"] == 2
