"""Run-time set-up: determinism switched on the way torch's own function does it, without loading Inductor."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

PROBE = r"""
import json, sys
import torch
from motionhint.runtime import seed_everything, use_deterministic_algorithms
seed_everything(3)
out = {"on": torch.are_deterministic_algorithms_enabled(),
       "warn_only": torch.is_deterministic_algorithms_warn_only_enabled(),
       "inductor_loaded": "torch._inductor" in sys.modules or "torch._dynamo" in sys.modules}
import torch._inductor.config as cfg
out["inductor_after_import"] = cfg.deterministic
use_deterministic_algorithms(False)
out["off"] = torch.are_deterministic_algorithms_enabled()
out["inductor_off"] = cfg.deterministic
print("RESULT " + json.dumps(out))
"""


@pytest.mark.slow
def test_deterministic_mode_without_importing_inductor():
    p = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, timeout=300)
    line = [x for x in p.stdout.splitlines() if x.startswith("RESULT ")]
    assert line, p.stderr[-3000:]
    out = json.loads(line[-1][len("RESULT "):])
    assert out == {"on": True, "warn_only": True, "inductor_loaded": False, "inductor_after_import": True,
                   "off": False, "inductor_off": False}
