"""motionhint.optim.Adam is torch.optim.Adam bit for bit, and keeps TorchDynamo out of the process."""

from __future__ import annotations

import copy
import subprocess
import sys

import pytest
import torch

from motionhint.optim import Adam


def _net(seed: int) -> torch.nn.Module:
    torch.manual_seed(seed)
    return torch.nn.Sequential(torch.nn.Conv2d(3, 4, 3), torch.nn.ReLU(), torch.nn.Flatten(),
                               torch.nn.Linear(4 * 6 * 6, 2))


def _train(opt_cls, steps: int, state=None, **kw):
    net = _net(0)
    opt = opt_cls(net.parameters(), **kw)
    if state is not None:
        net.load_state_dict(state[0])
        opt.load_state_dict(state[1])
    gen = torch.Generator().manual_seed(1)
    for _ in range(steps):
        x = torch.randn(5, 3, 8, 8, generator=gen)
        opt.zero_grad(set_to_none=True)
        loss = net(x).pow(2).mean()
        loss.backward()
        opt.step()
    return net, opt


@pytest.mark.parametrize("kw", [{"lr": 1e-3}, {"lr": 3e-2, "betas": (0.8, 0.99), "weight_decay": 1e-2}])
def test_the_same_parameters_and_state_as_torch_adam_bit_for_bit(kw):
    ours, o1 = _train(Adam, 7, **kw)
    ref, o2 = _train(torch.optim.Adam, 7, **kw)
    for a, b in zip(ours.parameters(), ref.parameters()):
        assert torch.equal(a, b)
    s1, s2 = o1.state_dict(), o2.state_dict()
    assert s1["param_groups"] == s2["param_groups"] and s1["state"].keys() == s2["state"].keys()
    for k in s1["state"]:
        for name in ("step", "exp_avg", "exp_avg_sq"):
            assert torch.equal(s1["state"][k][name], s2["state"][k][name]), (k, name)


def test_a_state_saved_by_either_resumes_in_the_other():
    net, opt = _train(torch.optim.Adam, 3, lr=1e-2)
    state = (net.state_dict(), opt.state_dict())
    # each resume from its own copy: loading keeps the saved tensors, which the steps then change in place
    ours, _ = _train(Adam, 4, state=copy.deepcopy(state), lr=1e-2)
    ref, _ = _train(torch.optim.Adam, 4, state=copy.deepcopy(state), lr=1e-2)
    for a, b in zip(ours.parameters(), ref.parameters()):
        assert torch.equal(a, b)
    net2, opt2 = _train(Adam, 3, lr=1e-2)
    fresh = torch.optim.Adam(_net(0).parameters(), lr=1e-2)
    fresh.load_state_dict(opt2.state_dict())
    assert fresh.state_dict()["state"][0]["step"] == 3


@pytest.mark.slow
def test_training_with_it_does_not_import_dynamo():
    code = ("import sys, torch\nfrom motionhint.optim import Adam\nm = torch.nn.Linear(3, 2)\n"
            "o = Adam(m.parameters(), lr=0.1)\nfor _ in range(2):\n    o.zero_grad()\n"
            "    m(torch.ones(4, 3)).sum().backward()\n    o.step()\no.load_state_dict(o.state_dict())\n"
            "print('torch._dynamo' in sys.modules, 'sympy' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split() == ["False", "False"]
