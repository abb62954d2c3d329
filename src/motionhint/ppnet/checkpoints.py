"""PPnet checkpoints (I/O edge): ``ppnet.pth`` (a plain state dict) and ``ppnet.json`` beside it.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import torch

from motionhint.errors import CheckpointError, FormatError
from motionhint.ppnet.labels import centre_index
from motionhint.ppnet.model import FEATURES, INPUT_NORMS, RESIDUALS, PPNet, state_dict_shapes

__all__ = ["FORMAT_VERSION", "save_ppnet", "read_ppnet_info", "load_ppnet"]

FORMAT_VERSION = "motionhint-ppnet-1"


def save_ppnet(directory: str | Path, model: Any, info: dict[str, Any]) -> None:
    """Write ``<directory>/ppnet.pth`` (a plain state dict) and ``<directory>/ppnet.json`` (its config).

    ``info`` should hold at least ``centralize`` and ``scale_range_used``; the model's shape is added.
    """
    from motionhint.fileio import atomic_path, write_json

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().clone().contiguous() for k, v in model.state_dict().items()}
    with atomic_path(directory / "ppnet.pth") as tmp:
        torch.save(state, tmp)
    meta = {"format": FORMAT_VERSION, **model.config(), "centre_index": centre_index(
        model.seq_len, info.get("centralize", True)), **info}
    write_json(directory / "ppnet.json", meta)


def _infer_config(state: dict[str, Any], path: Path) -> dict[str, int]:
    w = state.get("lstm.weight_hh_l0")
    fm = state.get("fn_mean.weight")
    if w is None or fm is None or w.ndim != 2 or fm.ndim != 2 or w.shape[1] == 0:
        raise CheckpointError("not a PPnet state dict (needs lstm.weight_hh_l0 and fn_mean.weight)", path)
    hidden = int(w.shape[1])
    layers = len([k for k in state if re.fullmatch(r"lstm\.weight_ih_l\d+", k)])
    if fm.shape[1] % hidden:
        raise CheckpointError(f"fn_mean.weight has {fm.shape[1]} inputs, not a multiple of the hidden size "
                              f"{hidden}", path)
    return {"seq_len": int(fm.shape[1]) // hidden, "hidden": hidden, "layers": max(layers, 1)}


def read_ppnet_info(path: str | Path) -> dict[str, Any]:
    """The ``ppnet.json`` beside a checkpoint (``path`` is the folder or the ``.pth``); {} when absent."""
    from motionhint.fileio import read_json

    path = Path(path)
    meta = (path if path.is_dir() else path.parent) / "ppnet.json"
    if not meta.exists():
        return {}
    info = read_json(meta)
    if not isinstance(info, dict):
        raise FormatError("expected a JSON object", meta)
    return info


def load_ppnet(path: str | Path) -> Any:
    """Load a PPNet from ``ppnet.pth`` (or the folder holding it); ``weights_only`` loading.

    The shape comes from ``ppnet.json`` when present, else from the tensors (so the authors' released state
    dicts load; a ``module.`` prefix from DataParallel is accepted). Wrong keys, wrong shapes, a truncated
    or non-checkpoint file raise :class:`CheckpointError` naming the file.
    """
    path = Path(path)
    if path.is_dir():
        path = path / "ppnet.pth"
    if not path.exists():
        raise CheckpointError("PPnet checkpoint not found", path)
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # truncated zip, pickle garbage, unsafe objects...
        raise CheckpointError(f"cannot read the checkpoint ({type(e).__name__}: {str(e).splitlines()[0][:200]})",
                              path) from None
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise CheckpointError("expected a state dict of tensors", path)
    if state and all(k.startswith("module.") for k in state):
        state = {k[len("module."):]: v for k, v in state.items()}
    info = read_ppnet_info(path)
    cfg = {k: int(info[k]) for k in ("seq_len", "hidden", "layers") if k in info} or _infer_config(state, path)
    form = {}
    for key, allowed in (("input_norm", INPUT_NORMS), ("residual", RESIDUALS), ("features", FEATURES)):
        if key in info:          # absent (the released weights, older checkpoints): the paper's form
            if info[key] not in allowed:
                raise CheckpointError(f"ppnet.json: {key} must be one of {', '.join(allowed)}, got {info[key]!r}",
                                      path)
            form[key] = str(info[key])
    expected = state_dict_shapes(**cfg)
    missing = [k for k in expected if k not in state]
    extra = [k for k in state if k not in expected]
    if missing or extra:
        parts = []
        if missing:
            parts.append("missing " + ", ".join(missing))
        if extra:
            parts.append("unexpected " + ", ".join(extra))
        raise CheckpointError("wrong keys for a PPnet: " + "; ".join(parts), path)
    for k, shape in expected.items():
        if tuple(state[k].shape) != shape:
            raise CheckpointError(f"{k}: shape {list(state[k].shape)}, expected {list(shape)} "
                                  f"(seq_len {cfg['seq_len']}, hidden {cfg['hidden']})", path)
        if not torch.isfinite(state[k]).all():
            raise CheckpointError(f"{k}: non-finite weights", path)
    model = PPNet(**cfg, **form)
    model.load_state_dict({k: v.float() for k, v in state.items()})
    model.eval()
    return model
