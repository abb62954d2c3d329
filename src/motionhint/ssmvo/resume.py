"""A training run's resume state: the checkpoint ``<resume_dir>/last.pt``, the RNG states it carries, the
fingerprint a saved state must match to be resumed, and the stop on SIGTERM / SIGINT that saves it.

The checkpoint holds the model, the optimizer, the learning-rate schedule, the position (epoch, step in epoch), the
RNG states, the history and the state of an optional ``extra_state`` object (the fine-tuner's Pose Manager and loss
weights); the trainer (:mod:`.trainer`) writes it after every epoch, every ``checkpoint_every`` steps, and when a
:class:`StopFlag` is set, then raises :class:`TrainingInterrupted`.
"""

from __future__ import annotations

import contextlib
import random
import signal
import threading
from pathlib import Path
from typing import Any

import numpy as np
import torch

from motionhint.config import params_hash, to_dict
from motionhint.errors import CheckpointError, MotionHintError
from motionhint.fileio import atomic_path
from motionhint.ssmvo.train_params import TrainConfig

__all__ = ["CHECKPOINT_NAME", "CHECKPOINT_VERSION", "NEUTRAL_FIELDS", "TrainingInterrupted", "rng_state",
           "set_rng_state", "run_fingerprint", "training_modules", "load_checkpoint", "save_checkpoint", "STOP_SIGNALS", "StopFlag"]

CHECKPOINT_NAME = "last.pt"
CHECKPOINT_VERSION = 1
# configuration fields that do not change the numbers (a run may resume with other values)
NEUTRAL_FIELDS = ("epochs", "num_workers", "log_every", "disp_image_every", "checkpoint_every")


class TrainingInterrupted(MotionHintError):
    """Training stopped on SIGTERM or SIGINT after saving its state; running again resumes.

    ``exit_code`` is the shell's for the signal: 143 (SIGTERM, also the class default) or 130 (SIGINT)."""

    exit_code = 128 + int(signal.SIGTERM)

    def __init__(self, message: str, signum: int = int(signal.SIGTERM)):
        super().__init__(message)
        self.signum = int(signum)
        self.exit_code = 128 + self.signum



def rng_state() -> dict[str, Any]:
    np_state = np.random.get_state()
    state = {
        "torch": torch.get_rng_state(),
        "numpy": {"keys": torch.from_numpy(np.asarray(np_state[1], dtype=np.int64)), "pos": int(np_state[2]),
                  "has_gauss": int(np_state[3]), "gauss": float(np_state[4])},
        "python": [int(random.getstate()[0]), [int(v) for v in random.getstate()[1]]],
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state(("MT19937", n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["gauss"]))
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), None))
    if "cuda" in state and torch.cuda.is_available():
        with contextlib.suppress(Exception):
            torch.cuda.set_rng_state_all(state["cuda"])


def training_modules() -> list[str]:
    """The library modules a resume state's code digest covers: those loaded when training starts, less the
    tracking package (logging to MLflow changes no number, and it is loaded only where tracking is on)."""
    from motionhint.runtime import loaded_modules

    return [m for m in loaded_modules() if m != "motionhint.tracking" and not m.startswith("motionhint.tracking.")]


def run_fingerprint(cfg: TrainConfig, system: torch.nn.Module, n_samples: int, world_size: int) -> str:
    """What a resume state must match: the settings that change the numbers, the dataset size, the world size,
    the starting weights (a checksum: another seed or ``init_from`` is another run) and the source of the library
    modules loaded by then (:func:`motionhint.runtime.source_digest`: a state saved by other code is not resumed;
    the system, its losses, the dataset and the trainer are loaded when it is taken, and a change to a module the
    training never imports, such as the SLAM engine, leaves it as it was)."""
    from motionhint.runtime import source_digest

    c = to_dict(cfg)
    for k in NEUTRAL_FIELDS:
        c.pop(k, None)
    with torch.no_grad():
        state = system.state_dict()
        shapes = [[k, list(v.shape)] for k, v in state.items()]
        sums = [[float(v.double().sum()), float(v.double().square().sum())] for v in state.values()
                if v.is_floating_point()]
    return params_hash({"cfg": c, "system": type(system).__name__, "shapes": shapes, "start": sums,
                        "samples": int(n_samples), "world_size": int(world_size),
                        "code": source_digest(training_modules())})


def load_checkpoint(path: Path) -> dict[str, Any]:
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise CheckpointError(f"cannot read the training checkpoint ({type(e).__name__}: {str(e)[:200]}); "
                              "delete it to start afresh", path) from None
    if not isinstance(ck, dict) or ck.get("version") != CHECKPOINT_VERSION:
        raise CheckpointError("not a training checkpoint of this version; delete it to start afresh", path)
    return ck


def save_checkpoint(path: Path, state: dict[str, Any]) -> None:
    with atomic_path(path) as tmp:
        torch.save(state, tmp)



STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT)


class StopFlag:
    """Sets itself on SIGTERM or SIGINT (main thread only; the first signal wins, a repeated one changes
    nothing); restores the previous handlers on exit."""

    def __init__(self) -> None:
        self.signum: int | None = None
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> "StopFlag":
        if threading.current_thread() is threading.main_thread():
            for sig in STOP_SIGNALS:
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum: int, _frame: Any) -> None:
        if self.signum is None:
            self.signum = signum

    @property
    def name(self) -> str:
        return signal.Signals(self.signum).name if self.signum is not None else "a signal on another rank"

    def __exit__(self, *exc: Any) -> None:
        for sig, previous in self._previous.items():
            signal.signal(sig, previous if previous is not None else signal.SIG_DFL)

    @property
    def set(self) -> bool:
        return self.signum is not None
