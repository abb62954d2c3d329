"""A corpus of bad inputs: each gives a clear message naming what is wrong and where, a non-zero exit, no
partial output, and (for a DVC stage) no change to the DVC state."""

from __future__ import annotations

import importlib
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from motionhint.cli import main as cli_main
from motionhint.errors import CheckpointError, DatasetError, MotionHintError

ROOT = Path(__file__).resolve().parents[1]
BASE_PARAMS = yaml.safe_load((ROOT / "params.yaml").read_text())


def stage_main(name: str):
    return importlib.import_module(f"stages.{name}").main


def write_params(tmp_path: Path, edit) -> Path:
    p = json.loads(json.dumps(BASE_PARAMS))
    edit(p)
    path = tmp_path / "params.yaml"
    path.write_text(json.dumps(p, indent=1))   # JSON is YAML; every string stays quoted (think "09")
    return path


def _set(path: str, value):
    def edit(p):
        keys = path.split(".")
        node = p
        for k in keys[:-1]:
            node = node.setdefault(k, {})
        node[keys[-1]] = value
    return edit


# ---------------------------------------------------------------------------------------------------- params
PARAM_CASES = [
    # (stage, argv, edit, expected fragments of the message)
    ("synthesize", [], _set("synthesize.frams", 10), ["synthesize", "unknown key", "frams"]),
    ("synthesize", [], _set("synthesize.height", 33), ["synthesize.height"]),
    ("synthesize", [], _set("synthesize.sequences", "many"), ["synthesize.sequences", "integer"]),
    ("report", ["--table", "table9"], lambda p: None, ["unknown table", "table9"]),
    ("evaluate", ["--model-dir", "nowhere", "--name", "x"], _set("evaluate.align", "8dof"),
     ["evaluate.align", "8dof"]),
    ("ppnet", ["--variant", "unpaired"], _set("ppnet.variants.unpaired.centralize", "yes"),
     ["ppnet.variants.unpaired.centralize", "true or false"]),
    ("finetune", ["--ablation", "monodepth2-unpaired"], _set("ablations.monodepth2-unpaired.threshold", "high"),
     ["ablations.monodepth2-unpaired.threshold", "number"]),
    ("finetune", ["--ablation", "monodepth2-nothing"], lambda p: None, ["monodepth2-nothing"]),
    ("finetune", ["--ablation", "monodepth2-unpaired"], _set("finetune.train.learning_rate", 1e-5),
     ["finetune.train", "unknown key", "learning_rate"]),
    ("finetune", ["--ablation", "monodepth2-unpaired"], _set("finetune.lr", 1e-5),
     ["finetune", "unknown key", "'lr'", "train"]),
    ("import_trajectories", ["--source", "orbslam2_paired"],
     _set("trajectories.sources.orbslam2_paired.format", "g2o"), ["format", "g2o"]),
    ("pretrain", ["--system", "monodepth2"], _set("pretrain.common.batch_size", -4), ["batch_size"]),
    ("import_trajectories", ["--source", "orbslam2_paired"],
     _set("trajectories.sources.orbslam2_paired.run", {"engine": "orbslam2"}), ["run.engine", "orbslam2"]),
    ("orb_vocabulary", [], _set("trajectories.orbslam3.build.sequences", ["00", "09"]),
     ["trajectories.orbslam3.build.sequences", "test sequences (09)"]),
]


@pytest.mark.parametrize("stage,argv,edit,fragments", PARAM_CASES,
                         ids=[f"{c[0]}-{'-'.join(c[3][:1])}" for c in PARAM_CASES])
def test_bad_params(tmp_path, monkeypatch, capsys, stage, argv, edit, fragments):
    params = write_params(tmp_path, edit)
    monkeypatch.chdir(tmp_path)
    before = set(tmp_path.rglob("*"))
    rc = stage_main(stage)(argv + ["--params", str(params)])
    err = capsys.readouterr().err
    assert rc != 0
    assert err.startswith("error: ") or "\nerror: " in err, err
    for f in fragments:
        assert f in err, f"{f!r} not in {err!r}"
    new = set(tmp_path.rglob("*")) - before
    assert not [p for p in new if p.suffix not in (".db", ".lock") and "mlflow" not in str(p)
                and ".dvc" not in p.parts], f"partial outputs: {sorted(new)}"


def test_invalid_yaml_names_the_line(tmp_path, monkeypatch, capsys):
    bad = tmp_path / "params.yaml"
    bad.write_text("seed: 0\nsynthesize:\n  out: [unclosed\n  height: 32\n")
    monkeypatch.chdir(tmp_path)
    assert stage_main("synthesize")(["--params", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "params.yaml:" in err and "invalid YAML" in err


# ---------------------------------------------------------------------------------------------- trajectories
def _kitti_lines(n=30):
    out = []
    for i in range(n):
        T = np.eye(4)
        T[2, 3] = 0.8 * i
        out.append(" ".join(f"{v:.9e}" for v in T[:3].reshape(-1)))
    return out


def _bad_traj(kind: str) -> tuple[str, str, list[str]]:
    lines = _kitti_lines()
    if kind == "columns":
        lines[2] = " ".join(lines[2].split()[:11])
        return "kitti", "\n".join(lines), [":3:", "expected 12 numbers, got 11"]
    if kind == "nan":
        parts = lines[4].split()
        parts[3] = "nan"
        lines[4] = " ".join(parts)
        return "kitti", "\n".join(lines), [":5:"]
    if kind == "rotation":
        parts = lines[6].split()
        parts[0] = "1.5"
        lines[6] = " ".join(parts)
        return "kitti", "\n".join(lines), [":7:", "orthonormal"]
    if kind == "text":
        parts = lines[1].split()
        parts[5] = "abc"
        lines[1] = " ".join(parts)
        return "kitti", "\n".join(lines), [":2:"]
    if kind == "empty":
        return "kitti", "", ["empty"]
    if kind == "tum-decreasing":
        tum = [f"{t:.6f} 0 0 {t:.3f} 0 0 0 1" for t in (0.0, 0.1, 0.3, 0.2, 0.4)]
        return "tum", "\n".join(tum), [":4:"]
    if kind == "quaternion":
        tum = [f"{t:.6f} 0 0 {t:.3f} 0 0 0 1" for t in (0.0, 0.1, 0.2)]
        tum[1] = "0.100000 0 0 0.1 0 0 0 3"
        return "tum", "\n".join(tum), [":2:"]
    raise KeyError(kind)


TRAJ_CASES = ["columns", "nan", "rotation", "text", "empty", "tum-decreasing", "quaternion"]


@pytest.mark.parametrize("kind", TRAJ_CASES)
def test_bad_trajectory_files(tmp_path, capsys, kind):
    fmt, text, fragments = _bad_traj(kind)
    gt = tmp_path / "gt.txt"
    gt.write_text("\n".join(_kitti_lines()) + "\n")
    pred = tmp_path / "pred.txt"
    pred.write_text(text + ("\n" if text else ""))
    if fmt == "kitti":
        out = tmp_path / "out.json"
        rc = cli_main(["evaluate", "--gt", str(gt), "--pred", str(pred), "--pred-format", fmt, "--json", str(out)])
    else:
        times = tmp_path / "times.txt"
        times.write_text("\n".join(f"{0.1 * i:e}" for i in range(30)) + "\n")
        out = tmp_path / "out.txt"
        rc = cli_main(["import-trajectories", "--input", str(pred), "--format", fmt, "--times", str(times),
                       "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2
    assert "pred.txt" in err
    for f in fragments:
        assert f in err, f"{f!r} not in {err!r}"
    assert not out.exists()


def test_missing_trajectory_file_via_import(tmp_path, capsys):
    out = tmp_path / "out.txt"
    rc = cli_main(["import-trajectories", "--input", str(tmp_path / "nope.txt"), "--format", "tum",
                   "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and "nope.txt" in err
    assert not out.exists()


def test_unknown_format_flag_is_refused(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        cli_main(["import-trajectories", "--input", "x.txt", "--format", "g2o", "--out", str(tmp_path / "o.txt")])
    assert e.value.code == 2
    assert "g2o" in capsys.readouterr().err


# --------------------------------------------------------------------------------------------------- datasets
def test_missing_image_names_the_file(tmp_kitti):
    from motionhint.kitti import KittiOdometry

    root = tmp_kitti(sequences={"00": 6})
    victim = root / "sequences" / "00" / "image_2" / "000003.png"
    victim.unlink()
    with pytest.raises(DatasetError, match="000003"):
        KittiOdometry(root).sequence("00")


def test_bad_calib_names_file_and_line(tmp_kitti):
    from motionhint.kitti import KittiOdometry

    root = tmp_kitti(sequences={"00": 4})
    calib = root / "sequences" / "00" / "calib.txt"
    lines = calib.read_text().splitlines()
    lines[2] = "P2: 1 2 3"
    calib.write_text("\n".join(lines) + "\n")
    with pytest.raises(MotionHintError, match=r"calib\.txt:3"):
        KittiOdometry(root).sequence("00").calib


def test_times_count_mismatch(tmp_kitti):
    from motionhint.kitti import KittiOdometry

    root = tmp_kitti(sequences={"00": 5})
    times = root / "sequences" / "00" / "times.txt"
    times.write_text("\n".join(times.read_text().splitlines()[:3]) + "\n")
    with pytest.raises(DatasetError, match="times"):
        KittiOdometry(root).sequence("00")


@pytest.mark.slow
def test_short_sequences_give_no_ppnet_windows(tmp_path, monkeypatch, capsys):
    """A setup whose sequences are all shorter than PPnet's 21-frame window is refused by name."""
    from motionhint.trajectory import Trajectory, write_trajectory

    src = tmp_path / "data" / "trajectories" / "orbslam2_unpaired"
    seqs = BASE_PARAMS["ppnet"]["variants"]["unpaired"]["setup"][0]["sequences"]
    for seq in seqs:
        poses = np.repeat(np.eye(4)[None], 15, axis=0)
        poses[:, 2, 3] = np.arange(15) * 0.8
        write_trajectory(src / f"{seq}.txt", Trajectory(poses, frames=np.arange(15)), "kitti-indexed")
    (src / "segments.json").write_text(json.dumps({s: [[0, 14]] for s in seqs}))
    params = write_params(tmp_path, _set("ppnet.variants.unpaired.scale_range", [0.5, 2.0]))
    monkeypatch.chdir(tmp_path)
    rc = stage_main("ppnet")(["--variant", "unpaired", "--params", str(params)])
    err = capsys.readouterr().err
    assert rc == 2 and "window" in err, err
    assert not (tmp_path / "models").exists()


# ------------------------------------------------------------------------------------------------ checkpoints
def _ppnet_dir(tmp_path):
    from motionhint.ppnet.checkpoints import save_ppnet
    from motionhint.ppnet.model import PPNet

    d = tmp_path / "ppnet"
    save_ppnet(d, PPNet(), {"centralize": True})
    return d


def test_ppnet_checkpoint_wrong_keys(tmp_path):
    from motionhint.ppnet.checkpoints import load_ppnet

    d = _ppnet_dir(tmp_path)
    sd = torch.load(d / "ppnet.pth", weights_only=True)
    sd["fn_means.weight"] = sd.pop("fn_mean.weight")
    torch.save(sd, d / "ppnet.pth")
    with pytest.raises(CheckpointError, match="fn_mean"):
        load_ppnet(d)


def test_ppnet_checkpoint_wrong_shapes(tmp_path):
    from motionhint.ppnet.checkpoints import load_ppnet

    d = _ppnet_dir(tmp_path)
    sd = torch.load(d / "ppnet.pth", weights_only=True)
    sd["fn_mean.weight"] = torch.zeros(6, 99)
    torch.save(sd, d / "ppnet.pth")
    with pytest.raises(CheckpointError, match="ppnet.pth"):
        load_ppnet(d)


def test_ppnet_checkpoint_truncated(tmp_path):
    from motionhint.ppnet.checkpoints import load_ppnet

    d = _ppnet_dir(tmp_path)
    data = (d / "ppnet.pth").read_bytes()
    (d / "ppnet.pth").write_bytes(data[: len(data) // 3])
    with pytest.raises(CheckpointError, match="ppnet.pth"):
        load_ppnet(d)


@pytest.fixture(scope="module")
def md2_dir(tmp_path_factory):
    from motionhint.ssmvo.systems import build_system
    from motionhint.ssmvo.systems import SystemConfig

    d = tmp_path_factory.mktemp("md2")
    build_system("monodepth2", SystemConfig(height=64, width=64)).save(d)
    return d


def test_monodepth2_truncated_encoder(md2_dir, tmp_path):
    import shutil

    from motionhint.ssmvo.systems import load_system

    d = tmp_path / "m"
    shutil.copytree(md2_dir, d)
    data = (d / "encoder.pth").read_bytes()
    (d / "encoder.pth").write_bytes(data[:1000])
    with pytest.raises(CheckpointError, match="encoder.pth"):
        load_system(d, "monodepth2")


def test_monodepth2_wrong_shapes(md2_dir, tmp_path):
    import shutil

    from motionhint.ssmvo.systems import load_system

    d = tmp_path / "m"
    shutil.copytree(md2_dir, d)
    sd = torch.load(d / "pose.pth", weights_only=True)
    sd["net.3.weight"] = torch.zeros(7, 256, 1, 1)
    torch.save(sd, d / "pose.pth")
    with pytest.raises(CheckpointError, match=r"pose\.pth.*net\.3\.weight|net\.3\.weight.*pose\.pth"):
        load_system(d, "monodepth2")


def test_monodepth2_missing_file(md2_dir, tmp_path):
    import shutil

    from motionhint.ssmvo.systems import load_system

    d = tmp_path / "m"
    shutil.copytree(md2_dir, d)
    (d / "depth.pth").unlink()
    with pytest.raises(CheckpointError, match="depth.pth"):
        load_system(d, "monodepth2")


# ---------------------------------------------------------------------------------------------- DVC state
@pytest.mark.slow
def test_failed_stage_leaves_dvc_state_untouched(tmp_path):
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}:{os.environ.get('PATH', '')}",
           "MOTIONHINT_TRACKING": "0"}
    env.pop("DVC_ROOT", None)
    run = lambda *c, check=True: subprocess.run(list(c), cwd=tmp_path, env=env, capture_output=True, text=True,
                                                check=check)
    (tmp_path / "stages").mkdir()
    for name in ("synthesize.py", "_env.py"):
        (tmp_path / "stages" / name).write_text((ROOT / "stages" / name).read_text())
    params = json.loads(json.dumps(BASE_PARAMS))
    params["synthesize"]["height"] = -32
    (tmp_path / "params.yaml").write_text(json.dumps(params, indent=1))
    (tmp_path / "dvc.yaml").write_text(yaml.safe_dump({"stages": {"synthesize": {
        "cmd": "python stages/synthesize.py", "deps": ["stages/synthesize.py"], "params": ["seed", "synthesize"],
        "outs": ["data/synthetic"]}}}))
    run("git", "init", "-q")
    run(sys.executable, "-m", "dvc", "init", "-q")
    status_before = run(sys.executable, "-m", "dvc", "status", "--json").stdout
    r = run(sys.executable, "-m", "dvc", "repro", check=False)
    assert r.returncode != 0
    assert "synthesize.height" in (r.stdout + r.stderr)
    assert not (tmp_path / "data" / "synthetic").exists()
    assert not (tmp_path / "dvc.lock").exists()
    assert run(sys.executable, "-m", "dvc", "status", "--json").stdout == status_before
