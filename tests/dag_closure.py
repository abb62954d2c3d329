"""What each dvc.yaml stage's code is: the import closure of its script inside src/motionhint.

Computed from the code (``ast``: every ``import`` / ``from ... import`` anywhere in a module, function-level
imports included, so that a lazily imported module counts), never listed by hand. Used by tests/test_dag_deps.py.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path
from typing import Any

import yaml

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT / "src"
PACKAGE = "motionhint"

# Modules that cannot change any stage output, and why. The closure does not follow their own imports.
EXEMPT: dict[str, str] = {
    "src/motionhint/__init__.py": "package docstring and __version__ only (checked: no other statement)",
    "src/motionhint/ssmvo/__init__.py": "package docstring only (checked: no other statement)",
    "src/motionhint/ppnet/__init__.py": "package docstring only (checked: no other statement)",
    "src/motionhint/finetune/__init__.py": "package docstring only (checked: no other statement)",
    "src/motionhint/synthetic/__init__.py": "package docstring only (checked: no other statement)",
    "src/motionhint/errors.py": "exception classes: a failing stage writes nothing, so only error messages change",
    "src/motionhint/evaluation/__init__.py": "package docstring only (checked: no other statement)",
    "src/motionhint/importer/__init__.py": "package docstring only (checked: no other statement)",
    "src/motionhint/reporting/__init__.py": "package docstring only (checked: no other statement)",
    "src/motionhint/tracking/__init__.py": "package docstring only (checked: no other statement)",
    "src/motionhint/tracking/runs.py": "MLflow runs, params, metrics and artifacts (never fatal, never a stage output)",
    "src/motionhint/tracking/clients.py": "how tracking.runs talks to MLflow (REST or MLflow's client; never an output)",
    "src/motionhint/tracking/server.py": "the runner's MLflow server (imported by tracking.runs's callers only; no output)",
}

# Where an exempt module does reach an output, the stage depends on it after all.
NOT_EXEMPT_FOR: dict[str, dict[str, str]] = {
    "figures": {"src/motionhint/tracking/runs.py": "reports/README.md names the pipeline run (tracking.runs.pipeline_id)"},
}

CODE_PREFIXES = ("src/", "stages/")
_SCRIPT = re.compile(r"\bstages/[\w/]+\.py\b")


def module_file(name: str) -> Path | None:
    """The file of module ``name`` under src/ (a package's __init__.py), or None (not ours, or an attribute)."""
    p = SRC.joinpath(*name.split("."))
    if (p / "__init__.py").is_file():
        return p / "__init__.py"
    if p.with_suffix(".py").is_file():
        return p.with_suffix(".py")
    return None


def imported_names(path: Path, module: str) -> set[str]:
    """Dotted names a module imports: ``a.b`` for ``import a.b`` and ``from a import b`` (b may be a module)."""
    tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                parts = package.split(".")
                base = parts[: len(parts) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            names.add(mod)
            names.update(f"{mod}.{a.name}" for a in node.names)
    return names


def closure(script: Path, exempt: set[str]) -> set[str]:
    """Repository-relative paths of the package modules ``script`` loads (parent packages included).

    Modules in ``exempt`` are part of the result but their imports are not followed.
    """
    seen: dict[str, Path] = {}
    todo = [(script, "__main__")]
    while todo:
        path, module = todo.pop()
        if str(path.relative_to(ROOT)) in exempt:
            continue
        for name in imported_names(path, module):
            if name != PACKAGE and not name.startswith(PACKAGE + "."):
                continue
            parts = name.split(".")
            for i in range(1, len(parts) + 1):     # importing a.b.c runs a/__init__, a/b/__init__ too
                sub = ".".join(parts[:i])
                f = module_file(sub)
                if f is not None and sub not in seen:
                    seen[sub] = f
                    todo.append((f, sub))
    return {str(f.relative_to(ROOT)) for f in seen.values()}


def stage_bodies(dvc: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """``{stage block name: its definition}`` (a foreach block's ``do``: code deps are the same for every item)."""
    return {name: (st["do"] if "foreach" in st or "matrix" in st else st) for name, st in dvc["stages"].items()}


def stage_script(body: dict[str, Any]) -> str:
    found = _SCRIPT.findall(body["cmd"])
    if len(found) != 1:
        raise AssertionError(f"cannot tell the stage script of {body['cmd']!r}")
    return found[0]


def _dep_path(dep: Any) -> str:
    return next(iter(dep)) if isinstance(dep, dict) else str(dep)


def check_code_deps(stage: str, body: dict[str, Any]) -> list[str]:
    """Problems with one stage block's code deps: closure modules not covered, code deps outside the closure."""
    exempt = set(EXEMPT) - set(NOT_EXEMPT_FOR.get(stage, {}))
    script = stage_script(body)
    needed = closure(ROOT / script, exempt) - exempt
    deps = [_dep_path(d) for d in body.get("deps", [])]
    code = [d for d in deps if d.startswith(CODE_PREFIXES)]
    problems = []
    if script not in code:
        problems.append(f"{stage}: its script {script} is not a dep")
    for d in code:
        if "${" in d:
            problems.append(f"{stage}: code dep {d} is interpolated (code deps must be fixed paths)")
            continue
        p = ROOT / d
        if not p.exists():
            problems.append(f"{stage}: dep {d} does not exist")
        elif p.is_dir():
            files = {str(f.relative_to(ROOT)) for f in p.rglob("*.py")}
            unused = sorted(files - needed - set(EXEMPT))
            if unused:
                problems.append(f"{stage}: dep {d}/ holds modules the stage never imports: {', '.join(unused)} "
                                f"(list the used files instead)")
        elif p.suffix == ".py" and d != script and d not in needed:
            problems.append(f"{stage}: dep {d} is not imported by {script} (needless reruns)")
    for m in sorted(needed):
        if not any(m == d or m.startswith(d.rstrip("/") + "/") for d in code):
            problems.append(f"{stage}: {script} imports {m}, which is not a dep")
    return problems


def load_dvc(path: Path = ROOT / "dvc.yaml") -> dict[str, Any]:
    return yaml.safe_load(path.read_text(encoding="utf-8"))


# --------------------------------------------------------------------------------------------------------------
# params: the keys a stage reads (recorded by motionhint.config under MOTIONHINT_PARAMS_LOG) against its declaration
# --------------------------------------------------------------------------------------------------------------

def param_leaves(params: Any, prefix: str = "") -> set[str]:
    """Dotted keys of the values of a params mapping (a list, a scalar or an empty mapping is a value)."""
    if isinstance(params, dict) and params:
        out: set[str] = set()
        for k, v in params.items():
            out |= param_leaves(v, f"{prefix}.{k}" if prefix else str(k))
        return out
    return {prefix}


def _under(key: str, prefix: str) -> bool:
    return key == prefix or key.startswith(prefix + ".")


def params_problems(stage: str, declared: list[str], read: set[str], params: dict[str, Any]) -> list[str]:
    """Declared params keys and the keys read must agree up to declared prefixes: every key read is under a
    declared one, and every value under a declared key is read (else a change to it reruns the stage needlessly)."""
    leaves = param_leaves(params)
    problems = []
    for k in sorted(read):
        if not any(_under(k, d) for d in declared):
            problems.append(f"{stage}: reads {k}, which its params do not declare")
    for d in declared:
        under = {leaf for leaf in leaves if _under(leaf, d)}
        unread = sorted(under - read)
        if not under:
            problems.append(f"{stage}: declares {d}, which params.yaml does not have")
        elif unread:
            problems.append(f"{stage}: declares {d} but never reads {', '.join(unread)}")
    return problems


# --------------------------------------------------------------------------------------------------------------
# data: the files a stage reads (recorded by motionhint.stage under MOTIONHINT_READS_LOG) against its data deps
# --------------------------------------------------------------------------------------------------------------

def _within(path: str, folder: str) -> bool:
    return path == folder or path.startswith(folder.rstrip("/") + "/")


def data_dep_problems(stage: str, data_deps: list[str], own_outs: list[str], produced: list[str],
                      reads: set[str]) -> list[str]:
    """A stage's data deps against what it read (absolute paths): every file or folder it read inside what
    another stage produces (``produced``: every stage's outputs, its own excluded through ``own_outs``) lies under
    a data dep (else a change there reruns nothing), and every data dep had something read under it (else a
    change there reruns the stage needlessly)."""
    problems = []
    foreign = [o for o in produced if not any(_within(o, own) for own in own_outs)]
    for r in sorted(reads):
        if any(_within(r, own) for own in own_outs) or not any(_within(r, o) for o in foreign):
            continue
        if not any(_within(r, d) for d in data_deps):
            problems.append(f"{stage}: reads {r}, which no dep covers")
    for d in data_deps:
        if not any(_within(r, d) for r in reads):
            problems.append(f"{stage}: dep {d} is never read (needless reruns)")
    return problems
