"""Checkpoint files of the SSM-VO systems, in their published layouts.

MonoDepth2 (a folder, one state dict per network, MonoDepth2's exact key names):

* ``encoder.pth``       depth encoder ``encoder.conv1.weight`` ... plus ``height``, ``width``, ``use_stereo``
* ``depth.pth``         depth decoder ``decoder.0.conv.conv.weight`` ... ``decoder.13.conv.bias``
* ``pose_encoder.pth``  two-frame encoder ``encoder.conv1.weight`` (6 input channels) ...
* ``pose.pth``          pose decoder ``net.0.weight`` ... ``net.3.bias``

SC-Depth (SC-SfMLearner's release: a folder with two files, each ``{"epoch": int, "state_dict": ...}``):

* ``dispnet_model_best.pth.tar``   DispResNet ``encoder.encoder.conv1.weight``, ``decoder.decoder.N...``
* ``exp_pose_model_best.pth.tar``  PoseResNet ``encoder.encoder.*``, ``decoder.net.N...``

(``dispnet_checkpoint.pth.tar`` / ``exp_pose_checkpoint.pth.tar``, the release's last-epoch names, are read
when the ``model_best`` files are absent.)

Every file is read with ``torch.load(..., weights_only=True)``. A missing, truncated or corrupt file,
missing or unexpected keys, non-tensor values and shape mismatches raise :class:`CheckpointError` naming
the file. BatchNorm ``num_batches_tracked`` counters may be absent (older files lack them). Writes are
atomic, file by file.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

from motionhint.errors import CheckpointError
from motionhint.fileio import atomic_path
from motionhint.ssmvo.networks import ResNet, adapt_imagenet_state

__all__ = [
    "CheckpointError", "read_checkpoint", "check_state_dict", "load_state", "save_state",
    "MONODEPTH2_FILES", "SCDEPTH_DISP_FILES", "SCDEPTH_POSE_FILES", "ENCODER_META_KEYS",
    "save_monodepth2", "load_monodepth2", "save_scdepth", "load_scdepth", "load_imagenet_weights",
    "find_scdepth_files",
]

MONODEPTH2_FILES = ("encoder.pth", "depth.pth", "pose_encoder.pth", "pose.pth")
ENCODER_META_KEYS = ("height", "width", "use_stereo")
SCDEPTH_DISP_FILES = ("dispnet_model_best.pth.tar", "dispnet_checkpoint.pth.tar")
SCDEPTH_POSE_FILES = ("exp_pose_model_best.pth.tar", "exp_pose_checkpoint.pth.tar")
_OPTIONAL_SUFFIXES = ("num_batches_tracked",)
_SHOW = 5


def _few(keys: Iterable[str]) -> str:
    keys = sorted(keys)
    shown = ", ".join(keys[:_SHOW])
    return shown + (f" ... ({len(keys)} in all)" if len(keys) > _SHOW else "")


def read_checkpoint(path: str | Path) -> Any:
    """``torch.load(path, weights_only=True)`` on the CPU; unreadable files raise CheckpointError."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError("checkpoint file not found", path)
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # truncated zip, pickle errors, weights_only refusals all land here
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise CheckpointError(f"cannot read checkpoint (truncated, corrupt or not a weights file): {msg}",
                              path) from None


def check_state_dict(module: nn.Module, state: Any, path: str | Path,
                     ignore: Iterable[str] = ()) -> dict[str, torch.Tensor]:
    """Validate ``state`` against ``module.state_dict()``: keys, value types and shapes.

    ``ignore`` names extra non-weight entries that the file may hold (e.g. ``height``). Returns the
    tensors to load. Raises CheckpointError naming ``path``.
    """
    if not isinstance(state, Mapping):
        raise CheckpointError(f"expected a state dict (a mapping of names to tensors), got "
                              f"{type(state).__name__}", path)
    ignore = set(ignore)
    expected = module.state_dict()
    have = {k: v for k, v in state.items() if k not in ignore}
    missing = [k for k in expected if k not in have and not k.endswith(_OPTIONAL_SUFFIXES)]
    unexpected = [k for k in have if k not in expected]
    if missing or unexpected:
        parts = []
        if missing:
            parts.append(f"missing keys: {_few(missing)}")
        if unexpected:
            parts.append(f"unexpected keys: {_few(unexpected)}")
        raise CheckpointError("; ".join(parts), path)
    for k, v in have.items():
        if not isinstance(v, torch.Tensor):
            raise CheckpointError(f"key '{k}': expected a tensor, got {type(v).__name__}", path)
        if tuple(v.shape) != tuple(expected[k].shape):
            raise CheckpointError(f"shape mismatch for '{k}': expected {list(expected[k].shape)}, "
                                  f"got {list(v.shape)}", path)
    return have


def load_state(module: nn.Module, path: str | Path, ignore: Iterable[str] = (),
               unwrap: str | None = None) -> dict[str, Any]:
    """Load one checkpoint file into ``module`` (checked first); returns the file's other entries.

    ``unwrap``: the file is a mapping whose ``unwrap`` entry holds the state dict (SC-Depth's
    ``state_dict``); the other entries are returned. Otherwise the ``ignore`` entries are returned.
    """
    obj = read_checkpoint(path)
    extra: dict[str, Any] = {}
    if unwrap is not None:
        if not isinstance(obj, Mapping) or unwrap not in obj:
            raise CheckpointError(f"expected a mapping with a '{unwrap}' entry", path)
        extra = {k: v for k, v in obj.items() if k != unwrap}
        obj = obj[unwrap]
    tensors = check_state_dict(module, obj, path, ignore)
    if unwrap is None and isinstance(obj, Mapping):
        extra = {k: obj[k] for k in ignore if k in obj}
    result = module.load_state_dict(tensors, strict=False)
    leftover = [k for k in result.missing_keys if not k.endswith(_OPTIONAL_SUFFIXES)]
    if leftover or result.unexpected_keys:  # pragma: no cover - excluded by check_state_dict
        raise CheckpointError(f"state dict did not load: {_few(leftover + list(result.unexpected_keys))}", path)
    return extra


def save_state(path: str | Path, obj: Any) -> None:
    """``torch.save`` written atomically (a temporary name, then a rename)."""
    with atomic_path(path) as tmp:
        torch.save(obj, tmp)


def _cpu_state(module: nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().cpu().clone() for k, v in module.state_dict().items()}


# --------------------------------------------------------------------------------------------------------------
# MonoDepth2
# --------------------------------------------------------------------------------------------------------------

def save_monodepth2(out_dir: str | Path, encoder: nn.Module, depth: nn.Module, pose_encoder: nn.Module,
                    pose: nn.Module, height: int, width: int, use_stereo: bool = False) -> list[Path]:
    """Write the four MonoDepth2 files into ``out_dir`` (created); returns their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    enc = _cpu_state(encoder)
    enc.update({"height": int(height), "width": int(width), "use_stereo": bool(use_stereo)})
    items = [(enc, "encoder.pth"), (_cpu_state(depth), "depth.pth"),
             (_cpu_state(pose_encoder), "pose_encoder.pth"), (_cpu_state(pose), "pose.pth")]
    paths = []
    for state, name in items:
        save_state(out / name, state)
        paths.append(out / name)
    return paths


def load_monodepth2(in_dir: str | Path, encoder: nn.Module, depth: nn.Module, pose_encoder: nn.Module,
                    pose: nn.Module) -> dict[str, Any]:
    """Load a MonoDepth2 folder; returns the encoder's ``height``, ``width``, ``use_stereo`` (where present)."""
    d = Path(in_dir)
    if not d.is_dir():
        raise CheckpointError("MonoDepth2 model folder not found", d)
    meta = load_state(encoder, d / "encoder.pth", ignore=ENCODER_META_KEYS)
    load_state(depth, d / "depth.pth")
    load_state(pose_encoder, d / "pose_encoder.pth")
    load_state(pose, d / "pose.pth")
    for k in ("height", "width"):
        if k in meta and (isinstance(meta[k], bool) or not isinstance(meta[k], int) or meta[k] <= 0):
            raise CheckpointError(f"'{k}' must be a positive integer, got {meta[k]!r}", d / "encoder.pth")
    return meta


# --------------------------------------------------------------------------------------------------------------
# SC-Depth
# --------------------------------------------------------------------------------------------------------------

def find_scdepth_files(in_dir: str | Path) -> tuple[Path, Path]:
    """The depth and pose files of an SC-Depth folder (``model_best`` first, else ``checkpoint``)."""
    d = Path(in_dir)
    if not d.is_dir():
        raise CheckpointError("SC-Depth model folder not found", d)
    found = []
    for names in (SCDEPTH_DISP_FILES, SCDEPTH_POSE_FILES):
        hit = next((d / n for n in names if (d / n).is_file()), None)
        if hit is None:
            raise CheckpointError(f"checkpoint file not found (looked for {' or '.join(names)})", d / names[0])
        found.append(hit)
    return found[0], found[1]


def save_scdepth(out_dir: str | Path, dispnet: nn.Module, posenet: nn.Module, epoch: int = 0) -> list[Path]:
    """Write ``dispnet_model_best.pth.tar`` and ``exp_pose_model_best.pth.tar`` into ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / SCDEPTH_DISP_FILES[0], out / SCDEPTH_POSE_FILES[0]]
    for module, path in zip((dispnet, posenet), paths):
        save_state(path, {"epoch": int(epoch), "state_dict": _cpu_state(module)})
    return paths


def load_scdepth(in_dir: str | Path, dispnet: nn.Module, posenet: nn.Module) -> dict[str, Any]:
    """Load an SC-Depth folder; returns ``{"epoch": ...}`` of the depth file (where present)."""
    disp_path, pose_path = find_scdepth_files(in_dir)
    meta = load_state(dispnet, disp_path, unwrap="state_dict")
    load_state(posenet, pose_path, unwrap="state_dict")
    return {k: v for k, v in meta.items() if k == "epoch"}


# --------------------------------------------------------------------------------------------------------------
# ImageNet initialisation
# --------------------------------------------------------------------------------------------------------------

def load_imagenet_weights(resnet: ResNet, path: str | Path) -> None:
    """Initialise ``resnet`` from a torchvision-format ResNet-18 ImageNet state dict file.

    For a multi-frame encoder (``conv1`` with ``3 k`` input channels) the three-channel ``conv1`` is
    repeated ``k`` times and divided by ``k``. Nothing is downloaded: the file is the user's.
    """
    state = read_checkpoint(path)
    if not isinstance(state, Mapping):
        raise CheckpointError(f"expected a torchvision ResNet state dict, got {type(state).__name__}", path)
    in_ch = resnet.conv1.weight.shape[1]
    w = state.get("conv1.weight")
    if isinstance(w, torch.Tensor) and w.dim() == 4 and w.shape[1] == 3 and in_ch % 3 == 0:
        state = adapt_imagenet_state(state, in_ch // 3)
    tensors = check_state_dict(resnet, state, path)
    resnet.load_state_dict(tensors, strict=False)
