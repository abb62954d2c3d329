"""Run-time set-up shared by every stage: device choice, seeds, determinism, threads."""

from __future__ import annotations

import contextlib
import os
import random
from typing import Iterable, Iterator

import numpy as np


def resolve_device(name: str = "auto") -> "torch.device":  # noqa: F821
    """``auto`` -> CUDA when present, else CPU; ``cpu``, ``cuda``, ``cuda:1`` as given."""
    import torch

    from motionhint.errors import ParamsError

    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ParamsError(f"device '{name}' asked for, but CUDA is not available here", "params.yaml")
    try:
        return torch.device(name)
    except RuntimeError as e:
        raise ParamsError(f"unknown device '{name}': {e}", "params.yaml") from None


def seed_everything(seed: int, deterministic: bool = True) -> None:
    """Seed python, numpy and torch; make torch kernels deterministic (same seed -> same numbers)."""
    import torch

    random.seed(seed)
    np.random.seed(seed % (2**32))
    torch.manual_seed(seed)
    if deterministic:
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
        use_deterministic_algorithms(True, warn_only=True)
        torch.backends.cudnn.benchmark = False
        torch.backends.cudnn.deterministic = True


def use_deterministic_algorithms(mode: bool, warn_only: bool = False) -> None:
    """``torch.use_deterministic_algorithms`` without importing TorchInductor.

    torch's own function imports ``torch._inductor.config`` (and with it TorchDynamo, SymPy and FX: 1.3-2 CPU-s,
    the largest single import of a training stage) only to copy the flag into Inductor's config. No stage here
    compiles, so the flag goes to ATen directly, and Inductor gets it through ``TORCHINDUCTOR_DETERMINISTIC``,
    which its config reads when it is imported; where Inductor is loaded already, its config is set as torch
    would set it.
    """
    import sys

    import torch

    os.environ["TORCHINDUCTOR_DETERMINISTIC"] = "1" if mode else "0"
    inductor = sys.modules.get("torch._inductor.config")
    if inductor is not None:
        inductor.deterministic = mode
    torch._C._set_deterministic_algorithms(mode, warn_only=warn_only)


def configure_threads(num_threads: int | None = None) -> None:
    """Pin torch's intra-op threads (0/None: leave torch's default)."""
    import torch

    if num_threads:
        torch.set_num_threads(int(num_threads))


@contextlib.contextmanager
def torch_threads(num_threads: int) -> Iterator[None]:
    """Run a block with ``num_threads`` intra-op threads (0: leave them as they are), then restore the count.

    Small networks (PPnet's LSTM) run fastest on one thread: handing their tiny kernels to a second OpenMP thread
    costs more than it saves (up to 4x slower on a 2-core machine).
    """
    import torch

    before = torch.get_num_threads()
    if num_threads:
        torch.set_num_threads(int(num_threads))
    try:
        yield
    finally:
        torch.set_num_threads(before)


def source_digest(modules: Iterable[str] | None = None) -> str:
    """A short hash of the library's Python source (``motionhint/**/*.py``, names and bytes, sorted).

    Resume states carry it: a state saved by other code is not resumed (the numbers would mix two versions).
    ``modules`` (module names, e.g. :func:`loaded_modules`) restricts it to those modules' files, so that a
    change to code the run never loaded (the SLAM engine, the importer) does not refuse a training's resume.
    """
    import hashlib
    from pathlib import Path

    root = Path(__file__).resolve().parent
    if modules is None:
        files = sorted(root.rglob("*.py"))
    else:
        import sys

        files = set()
        for name in modules:
            f = getattr(sys.modules.get(name), "__file__", None)
            if f and Path(f).resolve().is_relative_to(root):
                files.add(Path(f).resolve())
        files = sorted(files)
    h = hashlib.sha256()
    for p in files:
        h.update(str(p.relative_to(root)).encode())
        h.update(b"\0")
        h.update(p.read_bytes())
    return h.hexdigest()[:12]


def loaded_modules() -> list[str]:
    """The library's modules this process has imported so far (``motionhint`` and ``motionhint.*``), sorted."""
    import sys

    return sorted(n for n in list(sys.modules) if n == "motionhint" or n.startswith("motionhint."))
