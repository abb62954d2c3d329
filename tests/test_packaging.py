"""Packaging: pyproject's dependency ranges admit the pinned lock, every third-party import is declared, and a
built wheel carries the package data (imported from the wheel itself, outside the source tree)."""

from __future__ import annotations

import ast
import os
import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

ROOT = Path(__file__).resolve().parents[1]

# import name -> distribution, where they differ
DISTRIBUTION_OF = {"cv2": "opencv-python-headless", "yaml": "PyYAML", "ruamel": "ruamel.yaml", "PIL": "pillow"}


def _declared(extras: bool = True) -> dict[str, Requirement]:
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    reqs = [Requirement(r) for r in meta["dependencies"]]
    # the optional engines' extras (not the test tools): pinned in requirements-<extra>.txt, installed by make
    for extra, items in meta.get("optional-dependencies", {}).items():
        if extra != "test" and extras:
            reqs += [Requirement(r) for r in items]
    return {canonicalize_name(r.name): r for r in reqs}


def _pins() -> dict[str, str]:
    pins = {}
    for lock in ["requirements.txt"] + sorted(p.name for p in ROOT.glob("requirements-*.txt")):
        for n, line in enumerate((ROOT / lock).read_text().splitlines(), 1):
            line = line.split("#")[0].strip()
            if not line:
                continue
            name, sep, version = line.partition("==")
            assert sep, f"{lock}:{n}: not a pin: {line!r}"
            pins[canonicalize_name(name)] = version.strip()
    return pins


def test_pinned_lock_satisfies_the_declared_ranges():
    pins = _pins()
    for name, req in _declared().items():
        assert name in pins, f"{req} is declared in pyproject.toml but not pinned in requirements.txt"
        assert req.specifier.contains(pins[name], prereleases=True), f"pin {name}=={pins[name]} is outside {req}"
    assert _declared()["torch"].specifier.contains("2.13.0")


def test_every_third_party_import_is_declared():
    stdlib = set(sys.stdlib_module_names)
    found: dict[str, str] = {}
    for path in sorted((ROOT / "src" / "motionhint").rglob("*.py")) + sorted((ROOT / "stages").glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            for n in names:
                top = n.split(".")[0]
                if top not in stdlib and top not in ("motionhint", "__future__"):
                    found.setdefault(top, str(path.relative_to(ROOT)))
    declared = set(_declared())
    missing = {top: where for top, where in found.items()
               if canonicalize_name(DISTRIBUTION_OF.get(top, top)) not in declared}
    assert not missing, f"imported but not declared in pyproject.toml: {missing}"


@pytest.mark.timeout(600)
def test_built_wheel_carries_package_data_and_imports(tmp_path):
    """``pip wheel --no-deps --no-build-isolation`` of a copy of the project (the tree stays clean), then the
    package imported from the wheel file (zipimport) in a fresh interpreter reads its data from the wheel."""
    src = tmp_path / "project"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(ROOT / name, src / name)
    shutil.copytree(ROOT / "src", src / "src", ignore=shutil.ignore_patterns("__pycache__", "*.egg-info"))
    dist = tmp_path / "dist"
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                        "--disable-pip-version-check", "-w", str(dist), str(src)],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    (wheel,) = dist.glob("motionhint-*.whl")
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
        meta = z.read(next(n for n in names if n.endswith(".dist-info/METADATA"))).decode()
    assert "motionhint/paper_numbers.yaml" in names and "motionhint/ssmvo/trainer.py" in names
    assert "motionhint/ppnet/checkpoints.py" in names
    assert {"motionhint/finetune/run.py", "motionhint/cli/__init__.py", "motionhint/importer/files.py"} <= names
    requires = {canonicalize_name(Requirement(line.split(":", 1)[1].strip()).name)
                for line in meta.splitlines() if line.startswith("Requires-Dist:") and "extra ==" not in line}
    assert requires == set(_declared(extras=False))

    probe = (
        "import sys; sys.path.insert(0, sys.argv[1])\n"
        "import motionhint, motionhint.reporting.tables as rep\n"
        "assert motionhint.__file__.startswith(sys.argv[1]), motionhint.__file__\n"
        "nums = rep.paper_numbers()\n"
        "assert isinstance(nums, dict) and nums, nums\n"
        "print('from', motionhint.__file__, 'keys', sorted(nums)[:3])\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    r = subprocess.run([sys.executable, "-I", "-c", probe, str(wheel)], capture_output=True, text=True,
                       cwd=tmp_path, env=env, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert f"from {wheel}" in r.stdout
