"""The Pose Manager fill of stage ``fill@<system>``: its settings, the pass, and its files (``pose_manager.npz``,
``fill.json``) with what they were made from.

The pass (:func:`make_fill`) runs the pre-trained system once over the training samples (``fill: pose``: the pose
network over every consecutive pair the samples cover; ``forward``: the full forward pass, each entry with its
photometric loss). ``models/fill/<system>/`` holds

- ``pose_manager.npz``: the Pose Manager's arrays (``<seq>_<side>_rel|loss|filled``) and the fill's statistics;
- ``fill.json``: what the fill was made from (:func:`fill_identity`: system, pre-trained files' digest, sequences,
  image size, fill settings, device type) and its statistics. ``finetune@<row>`` checks it against its own inputs
  (:func:`read_fill`), so a fill made from other inputs (the stage script run by hand) is an error rather than a
  silently wrong label.

The fill involves no random draw (eval mode, no augmentation; tests/test_finetune.py checks that two seeds give
the same arrays), so it does not read ``seed``: a seed that changes only the fine-tuning reruns the fine-tunes,
not the fill. The baselines (``motion_loss: false``) do not read the fill; every row of a system still depends
on it in dvc.yaml (a foreach cannot vary its deps by row), which costs no extra rerun: the fill changes only
with the pre-trained model, the dataset or ``finetune.*`` params that every row declares anyway.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Mapping

import numpy as np

from motionhint.config import require
from motionhint.errors import FormatError, ParamsError
from motionhint.finetune.pose_manager import PoseManager

__all__ = ["FillConfig", "FILL_FILE", "FILL_INFO", "fill_pose_manager", "save_pose_manager", "load_pose_manager",
           "make_fill", "fill_identity", "write_fill", "read_fill", "folder_digest"]


@dataclass
class FillConfig:
    """The Pose Manager fill's settings (stage ``fill@<system>``): ``finetune.fill`` and
    ``finetune.predict_batch``, with :class:`~motionhint.finetune.options.FinetuneConfig`'s meanings and defaults.
    The fill kind is shared by every row; rows without a motion loss (the baselines) do not read the fill."""

    fill: Literal["forward", "pose"] = "forward"
    predict_batch: int = 8

    @classmethod
    def from_finetune(cls, section: Any, where: str = "finetune") -> "FillConfig":
        """Read only the fill's two keys from the ``finetune`` section (the other keys are not the fill's)."""
        from motionhint.config import from_dict

        if section is not None and not isinstance(section, dict):
            raise ParamsError(f"{where}: expected a mapping, got {section!r}", "params.yaml")
        if isinstance(section, dict) and "fill_cache" in section:
            raise ParamsError(f"{where}.fill_cache: removed; the Pose Manager fill is the DVC stage fill@<system> "
                              f"(models/fill/<system>/), shared by the rows of that system", "params.yaml")
        picked = {k: section[k] for k in ("fill", "predict_batch") if isinstance(section, dict) and k in section}
        return from_dict(cls, picked, where)

    def validate(self, where: str) -> None:
        require(self.predict_batch >= 1, f"{where}.predict_batch", "must be >= 1")



def fill_pose_manager(pm: PoseManager, system: Any, dataset: Any, batch_size: int, device: Any,
                      mode: str = "forward") -> dict[str, Any]:
    """:meth:`PoseManager.fill`; ``mode="pose"`` reads the frames through :mod:`motionhint.ssmvo.inference`."""
    if mode == "forward":
        return pm.fill(system, dataset, batch_size, device)
    if mode != "pose":
        raise ValueError(f"fill_pose_manager: unknown mode {mode!r}")
    from motionhint.kitti import KittiOdometry
    from motionhint.ssmvo.inference import predict_relative_pairs

    t0 = time.perf_counter()
    kitti = KittiOdometry(dataset.root)
    written = 0
    if getattr(dataset, "split", None) is not None:
        # only the entries the training samples write (each target t: entries t and t + 1): the frames the
        # split does not list stay holes, as in a forward fill and in the authors' Pose Manager
        for (number, side), targets in dataset.store_targets().items():
            seq = kitti.sequence(f"{number:02d}", validate=False)
            n = pm.num_frames(number, side)
            entries = np.unique(np.concatenate([targets, targets + 1]))
            entries = entries[(entries >= 1) & (entries < n)]
            rel = predict_relative_pairs(system, seq, (entries - 1).tolist(), dataset.height, dataset.width,
                                         batch_size, device, side=side)
            pm.set_entries(number, entries, rel, side=side)
            written += int(entries.size)
    else:
        side = int(getattr(dataset, "side", 2))
        for name, number in zip(dataset.sequences, dataset.sequence_numbers):
            seq = kitti.sequence(name, validate=False)
            n = pm.num_frames(number, side)
            rel = predict_relative_pairs(system, seq, range(n - 1), dataset.height, dataset.width, batch_size,
                                         device, side=side)
            pm.set_motions(number, rel, side=side)
            written += n - 1
    return {"mode": mode, "entries_written": written, "filled_fraction": pm.filled_fraction(),
            "seconds": time.perf_counter() - t0}


def save_pose_manager(pm: PoseManager, path: str | Path, stats: Mapping[str, Any]) -> None:
    """Write the Pose Manager's arrays and the fill statistics to ``path`` (``.npz``, atomically)."""
    import json

    from motionhint.fileio import atomic_path

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, __stats__=np.asarray(json.dumps(dict(stats))), **pm.state_dict())


def load_pose_manager(pm: PoseManager, path: str | Path) -> dict[str, Any]:
    """Fill ``pm`` from a file of :func:`save_pose_manager`; returns the statistics of the original fill."""
    import json

    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            state = {k: z[k] for k in z.files if k != "__stats__"}
            stats = json.loads(str(z["__stats__"])) if "__stats__" in z.files else {}
    except (OSError, ValueError, KeyError) as e:
        raise FormatError(f"cannot read the Pose Manager fill ({e}); delete it to fill afresh", path) from None
    pm.load_state_dict(state, source=path)
    return {**stats, "read_from": str(path)}


FILL_FILE = "pose_manager.npz"      # the filled Pose Manager (save_pose_manager), in models/fill/<system>/
FILL_INFO = "fill.json"             # what it was filled from (fill_identity) and the fill's statistics


def make_fill(pm: PoseManager, system: Any, dataset: Any, cfg: FillConfig, device: Any) -> dict[str, Any]:
    """Fill ``pm`` with one pass of the (pre-trained) ``system`` over ``dataset``'s frames without augmentation;
    returns the fill's statistics. No random draw is involved (eval mode, no augmentation): the same model,
    frames and settings give the same arrays whatever the seed (tests/test_finetune.py checks it)."""
    import copy

    import torch

    device = torch.device(device) if not isinstance(device, torch.device) else device
    system.to(device)
    plain = copy.copy(dataset)            # the same frames (and frame cache), without augmentation
    plain.augment = False
    return fill_pose_manager(pm, system, plain, cfg.predict_batch, device, cfg.fill)


def fill_identity(system: str, dataset: Any, cfg: FillConfig, device: Any, pretrain_digest: str) -> dict[str, Any]:
    """What a fill depends on, as recorded in ``fill.json`` and checked by :func:`read_fill`: the system and
    its pre-trained files (:func:`folder_digest`), the training sequences and image size, the split file's digest
    and the intrinsics where they are set (``dataset.split_file``, ``dataset.intrinsics``), the fill settings and
    the device type (a CUDA fill differs from a CPU one in the last bits). The seed is not part of it (see
    :func:`make_fill`)."""
    dev = getattr(device, "type", None) or str(device).split(":")[0]
    out = {"system": str(system), "dataset_root": str(dataset.root), "sequences": list(dataset.sequences),
           "side": int(getattr(dataset, "side", 2)), "height": int(dataset.height), "width": int(dataset.width),
           "fill": cfg.fill, "predict_batch": int(cfg.predict_batch), "device": dev,
           "pretrain_digest": str(pretrain_digest)}
    # a split file's samples (its bytes' digest) and MonoDepth2's intrinsics change what the fill holds; the
    # default (every frame of camera 2, calib.txt) keeps the identity it always had
    split = getattr(dataset, "split", None)
    if split is not None:
        out["split_digest"] = split.digest
    mode = getattr(dataset, "intrinsics_mode", "calib")
    if mode != "calib":
        out["intrinsics"] = mode
    return out


def write_fill(out_dir: str | Path, pm: PoseManager, stats: Mapping[str, Any], identity: Mapping[str, Any]) -> None:
    """``<out_dir>/pose_manager.npz`` and ``<out_dir>/fill.json`` (``identity`` + ``stats``); the caller makes
    ``out_dir`` atomic (the stage writes into :func:`motionhint.fileio.atomic_dir`)."""
    from motionhint.fileio import write_json

    out = Path(out_dir)
    save_pose_manager(pm, out / FILL_FILE, stats)
    write_json(out / FILL_INFO, {"identity": dict(identity), "stats": dict(stats)})


def read_fill(fill_dir: str | Path, pm: PoseManager, expect: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Load a fill of :func:`write_fill` into ``pm``; ``expect`` (:func:`fill_identity`) must match what the fill
    was made from, key by key, else a FormatError names the differing keys and the stage to rerun."""
    from motionhint.fileio import read_json

    fill_dir = Path(fill_dir)
    info_path = fill_dir / FILL_INFO
    rerun = f"run `dvc repro fill@{(expect or {}).get('system', '<system>')}`"
    if not info_path.is_file() or not (fill_dir / FILL_FILE).is_file():
        raise FormatError(f"no Pose Manager fill here ({FILL_INFO} and {FILL_FILE} expected); {rerun}", fill_dir)
    info = read_json(info_path)
    if not isinstance(info, dict) or not isinstance(info.get("identity"), dict):
        raise FormatError("not a Pose Manager fill description (no 'identity' mapping)", info_path)
    have = info["identity"]
    if expect is not None:
        diff = [k for k in sorted(expect) if have.get(k) != expect[k]]
        if diff:
            shown = "; ".join(f"{k}: fill {have.get(k)!r}, now {expect[k]!r}" for k in diff)
            raise FormatError(f"the Pose Manager fill was made from other inputs ({shown}); {rerun}", info_path)
    return load_pose_manager(pm, fill_dir / FILL_FILE)



def folder_digest(path: str | Path) -> str:
    """A short hash of every file's name and bytes under ``path`` (a model folder), in sorted order."""
    import hashlib

    h = hashlib.sha256()
    root = Path(path)
    for p in sorted(q for q in root.rglob("*") if q.is_file()):
        h.update(str(p.relative_to(root)).encode())
        h.update(b"\0")
        with open(p, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                h.update(chunk)
    return h.hexdigest()[:12]
