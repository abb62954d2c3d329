"""Training PPnet: Adam on the loss of paper eq. 2 with scale augmentation, the learning-rate schedule and
left-right mirroring, keeping the epoch with the best validation loss. ``ppnet.train.lr_schedule: cosine``
decays the learning rate to ``lr * lr_final``.
"""

from __future__ import annotations

import copy
import math
import time
from dataclasses import dataclass
from typing import Any, Callable

import torch

from motionhint.errors import DatasetError, MotionHintError
from motionhint.optim import Adam
from motionhint.ppnet.model import PPNet, ppnet_loss
from motionhint.ppnet.params import ModelParams, TrainParams
from motionhint.ppnet.windows import WindowSet, to_tensor


__all__ = ["TrainResult", "mirror_windows", "epoch_lr", "train_ppnet"]


@dataclass
class TrainResult:
    model: Any                      # PPNet with the best-on-validation weights
    history: list[dict[str, float]]
    best_epoch: int
    best_val_loss: float
    seconds: float


def _batched_loss(model: Any, x: torch.Tensor, y: torch.Tensor, gamma: float, k: float,
                  batch: int = 8192, steps: torch.Tensor | None = None) -> float:
    """Mean eq. 2 loss of windows ``x`` against ``y``; ``steps``: their ``model.lstm_inputs(x)`` when cached."""
    total, n = 0.0, x.shape[0]
    with torch.no_grad():
        for i in range(0, n, batch):
            m, lv = model(x[i:i + batch], None if steps is None else steps[i:i + batch])
            total += float(ppnet_loss(m, lv, y[i:i + batch], gamma, k)) * min(batch, n - i)
    return total / max(n, 1)


_MIRROR = (-1.0, 1.0, 1.0, 1.0, -1.0, -1.0)


def mirror_windows(x: torch.Tensor, y: torch.Tensor, which: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Windows ``which`` reflected left-right: every pose ``T`` becomes ``M T M`` with ``M = diag(-1, 1, 1)``.

    In 6-vectors: ``tx -> -tx`` and the rotation vector ``r -> (rx, -ry, -rz)`` (``M exp([r]) M =
    exp([det(M) M r])``): the same drive with left and right turns swapped, a window as plausible as the first.
    """
    m = torch.tensor(_MIRROR, dtype=x.dtype)
    f = torch.where(which[:, None], m[None, :], torch.ones_like(m)[None, :])
    return x * f[:, None, :], y * f


def epoch_lr(train_params: TrainParams, epoch: int) -> float:
    """The learning rate of epoch ``epoch`` (1-based): ``lr``, or a cosine from ``lr`` to ``lr * lr_final``."""
    tp = train_params
    if tp.lr_schedule == "constant" or tp.epochs == 1:
        return tp.lr
    w = 0.5 * (1.0 + math.cos(math.pi * (epoch - 1) / (tp.epochs - 1)))
    return tp.lr * (tp.lr_final + (1.0 - tp.lr_final) * w)


def train_ppnet(train: WindowSet, val: WindowSet, model_params: ModelParams, train_params: TrainParams,
                scale_range: tuple[float, float] | None, seed: int = 0, progress: bool | None = None,
                on_epoch: Callable[[int, dict[str, float]], None] | None = None) -> TrainResult:
    """Train PPnet with Adam on eq. 2; return the weights of the epoch with the lowest validation loss.

    Every training window gets a fresh scale factor (uniform in ``scale_range``) each epoch; the validation
    windows get one factor each, drawn once. The initial weights come from ``torch.manual_seed(seed)``, the
    data order and the factors from a generator seeded with ``seed``: same seed, same weights (on CPU, bit
    for bit). ``on_epoch(epoch, {"train_loss", "val_loss"})`` is called after each epoch (1-based). Training
    runs on ``train_params.threads`` intra-op threads.
    """
    from motionhint.runtime import torch_threads

    with torch_threads(train_params.threads):
        return _train_ppnet(train, val, model_params, train_params, scale_range, seed, progress, on_epoch)


def _train_ppnet(train: WindowSet, val: WindowSet, model_params: ModelParams, train_params: TrainParams,
                 scale_range: tuple[float, float] | None, seed: int = 0, progress: bool | None = None,
                 on_epoch: Callable[[int, dict[str, float]], None] | None = None) -> TrainResult:
    if len(train) == 0 or len(val) == 0:
        raise DatasetError(f"PPnet training needs windows: got {len(train)} training and {len(val)} validation")
    if train.seq_len != model_params.seq_len:
        raise ValueError(f"train_ppnet: windows have {train.seq_len} inputs, the model reads {model_params.seq_len}")
    tp = train_params
    progress = tp.progress if progress is None else progress
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = PPNet(model_params.seq_len, model_params.hidden, model_params.layers, model_params.input_norm,
                      model_params.residual, model_params.features)
    gen = torch.Generator().manual_seed(int(seed))
    val_gen = torch.Generator().manual_seed(int(seed) + 1)
    X, Y = to_tensor(train.inputs), to_tensor(train.targets)
    Xv, Yv = to_tensor(val.inputs), to_tensor(val.targets)
    if scale_range is not None:
        lo, hi = scale_range
        fv = lo + (hi - lo) * torch.rand(len(val), generator=val_gen, dtype=torch.float64)
        fv = fv.to(torch.float32)
        Xv = Xv.clone()
        Yv = Yv.clone()
        Xv[..., :3] *= fv[:, None, None]
        Yv[:, :3] *= fv[:, None]
    # step features depend on the windows alone (their scale too, when normalised): computed once, not per step
    # the validation windows (and their scale factors) are fixed: their step features too
    cached = None
    with torch.no_grad():
        cached_val = model.lstm_inputs(Xv)
        if not tp.mirror and (scale_range is None or model.input_norm == "step"):
            cached = model.lstm_inputs(X)
    opt = Adam(model.parameters(), lr=tp.lr, betas=tuple(tp.betas))
    n = len(train)
    best = (math.inf, 0, copy.deepcopy(model.state_dict()))
    history = []
    t0 = time.perf_counter()
    from tqdm import tqdm

    bar = tqdm(range(1, tp.epochs + 1), desc="ppnet", unit="epoch", disable=not progress, leave=False)
    for epoch in bar:
        model.train()
        for group in opt.param_groups:
            group["lr"] = epoch_lr(tp, epoch)
        order = torch.randperm(n, generator=gen)
        if scale_range is not None:
            f = (lo + (hi - lo) * torch.rand(n, generator=gen, dtype=torch.float64)).to(torch.float32)
        if tp.mirror:
            flip = torch.rand(n, generator=gen) < 0.5
        total = 0.0
        for i in range(0, n, tp.batch_size):
            idx = order[i:i + tp.batch_size]
            x, y = X[idx], Y[idx]
            if tp.mirror:
                x, y = mirror_windows(x, y, flip[idx])
            if scale_range is not None:
                fb = f[idx]
                x = torch.cat([x[..., :3] * fb[:, None, None], x[..., 3:]], -1)
                y = torch.cat([y[:, :3] * fb[:, None], y[:, 3:]], -1)
            mean, logvar = model(x, None if cached is None else cached[idx])
            loss = ppnet_loss(mean, logvar, y, tp.gamma, tp.k)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(idx)
        model.eval()
        train_loss = total / n
        val_loss = _batched_loss(model, Xv, Yv, tp.gamma, tp.k, steps=cached_val)
        if not math.isfinite(train_loss):
            raise MotionHintError(f"PPnet training diverged at epoch {epoch} (loss {train_loss})")
        rec = {"train_loss": train_loss, "val_loss": val_loss}
        history.append({"epoch": epoch, **rec})
        if val_loss < best[0]:
            best = (val_loss, epoch, copy.deepcopy(model.state_dict()))
        bar.set_postfix(train=f"{train_loss:.4f}", val=f"{val_loss:.4f}", best=best[1])
        if on_epoch is not None:
            on_epoch(epoch, rec)
    bar.close()
    model.load_state_dict(best[2])
    model.eval()
    return TrainResult(model, history, best[1], best[0], time.perf_counter() - t0)
