"""Adam, exactly ``torch.optim.Adam``, without importing TorchDynamo on the way.

``torch.optim.Optimizer`` wraps ``add_param_group`` (called by its constructor), ``zero_grad``, ``state_dict`` and
``load_state_dict`` in ``torch._disable_dynamo``, and every optimizer's ``step`` in a wrapper that runs
``import torch._dynamo`` on each call, to keep ``torch.compile`` out of them. In eager mode neither does anything
else, but the first call imports TorchDynamo (and with it SymPy and much of torch.fx): ~1.3 CPU-s in every
training stage, a fine-tune of the smoke profile's two steps included. :class:`Adam` calls the same methods of
torch's classes without those wrappers (Python's ``__wrapped__``, which ``functools.wraps`` sets on them), under
the ``no_grad`` mode the step wrapper sets. The arithmetic is torch's own code, so the parameters after each step,
the state dict and its format are those of ``torch.optim.Adam`` bit for bit (tests/test_optim.py), and a state
saved by either loads into the other. Where a torch release no longer exposes ``__wrapped__``, the wrapped
methods run: the same numbers, with the import.
"""

from __future__ import annotations

from typing import Any, Callable

import torch

__all__ = ["Adam"]


def _undecorated(fn: Callable) -> Callable:
    return getattr(fn, "__wrapped__", fn)


_STEP = _undecorated(torch.optim.Adam.step)


class Adam(torch.optim.Adam):
    """``torch.optim.Adam(params, lr=..., betas=..., weight_decay=...)``, with the same arguments."""

    add_param_group = _undecorated(torch.optim.Optimizer.add_param_group)
    zero_grad = _undecorated(torch.optim.Optimizer.zero_grad)
    state_dict = _undecorated(torch.optim.Optimizer.state_dict)
    load_state_dict = _undecorated(torch.optim.Optimizer.load_state_dict)

    def step(self, closure: Callable[[], Any] | None = None) -> Any:
        if _STEP is torch.optim.Adam.step:               # no raw step to call: torch's wrapped one
            return super().step(closure)
        with torch.set_grad_enabled(bool(self.defaults["differentiable"])):
            return _STEP(self, closure)
