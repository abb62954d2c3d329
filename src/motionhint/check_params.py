"""``motionhint check-params [--params FILE] [--profile P]``: validate the whole resolved params of a profile.

The profile's files are merged over ``--params`` in memory (as ``motionhint profile`` would write them; nothing is
written) and every section goes through the strict parser its stage uses, so a typo in any key of any profile is
found before a stage starts, with the dotted path of the key. Unknown top-level sections are errors too.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Callable

import yaml

from motionhint.config import from_dict, get_section
from motionhint.errors import ParamsError


@dataclasses.dataclass(frozen=True)
class TrackingParams:
    """``tracking`` (read by motionhint.tracking): the MLflow experiment and store."""

    experiment: str = "motionhint"
    uri: str = ""                  # empty: sqlite:///<project root>/mlflow.db (MLFLOW_TRACKING_URI overrides)


def _ablations(params: dict[str, Any]) -> None:
    from motionhint.finetune.options import AblationConfig

    rows = get_section(params, "ablations")
    if not isinstance(rows, dict) or not rows:
        raise ParamsError("ablations: expected a mapping of row names to rows", "params.yaml")
    for name, row in rows.items():
        from_dict(AblationConfig, row, f"ablations.{name}")


def _finetune(params: dict[str, Any]) -> None:
    from motionhint.finetune.fill import FillConfig
    from motionhint.finetune.options import FinetuneConfig

    from_dict(FinetuneConfig, params.get("finetune"), "finetune")
    FillConfig.from_finetune(params.get("finetune"), "finetune")


def _pretrain(params: dict[str, Any]) -> None:
    from motionhint.ssmvo.train_params import load_pretrain_settings

    for system in ("monodepth2", "scdepth"):
        load_pretrain_settings(params, system)


def _synthesize(params: dict[str, Any]) -> None:
    from motionhint.synthetic.params import synthesize_params

    synthesize_params(params.get("synthesize"))


def _trajectories(params: dict[str, Any]) -> None:
    from motionhint.importer.params import trajectories_params

    trajectories_params(get_section(params, "trajectories"))


def _ppnet(params: dict[str, Any]) -> None:
    from motionhint.ppnet.params import parse_ppnet_params

    parse_ppnet_params(get_section(params, "ppnet"))


def _evaluate(params: dict[str, Any]) -> None:
    from motionhint.evaluation.params import EvaluateParams

    from_dict(EvaluateParams, params.get("evaluate"), "evaluate")


def _tracking(params: dict[str, Any]) -> None:
    from_dict(TrackingParams, params.get("tracking"), "tracking")


def _shared(params: dict[str, Any]) -> None:
    from motionhint.shared_params import shared_params

    shared_params(params)


# section -> its stage's parser; the shared ones (seed, device, num_threads, dataset, report) go together
PARSERS: dict[str, Callable[[dict[str, Any]], None]] = {
    "shared": _shared, "synthesize": _synthesize, "trajectories": _trajectories, "ppnet": _ppnet,
    "pretrain": _pretrain, "finetune": _finetune, "ablations": _ablations, "evaluate": _evaluate,
    "tracking": _tracking,
}


def _known_sections() -> set[str]:
    from motionhint.shared_params import SECTIONS

    return (set(PARSERS) - {"shared"}) | set(SECTIONS)


def resolved_params(params_path: Path, profile: str | None) -> tuple[dict[str, Any], list[Path]]:
    """``params_path`` with the profile's files merged over it (in memory), and those files."""
    from motionhint.config import load_params
    from motionhint.profiles import deep_merge, profile_files

    params = dict(load_params(params_path))
    files = profile_files(params_path.resolve().parent, profile) if profile else []
    for f in files:
        try:
            over = yaml.safe_load(f.read_text(encoding="utf-8"))
        except yaml.YAMLError as e:
            line = getattr(getattr(e, "problem_mark", None), "line", None)
            raise ParamsError(f"invalid YAML: {getattr(e, 'problem', e)}", f, None if line is None else line + 1) \
                from None
        if over is None:
            continue
        if not isinstance(over, dict):
            raise ParamsError("a profile file must be a mapping", f)
        deep_merge(params, over)
    return params, files


def check_params(params: dict[str, Any]) -> list[str]:
    """Validate every section of ``params``; returns the sections checked. Raises a ParamsError naming the key."""
    unknown = sorted(set(params) - _known_sections())
    if unknown:
        raise ParamsError(f"unknown top-level section{'s' if len(unknown) > 1 else ''} "
                          f"{', '.join(map(repr, unknown))} (known: {', '.join(sorted(_known_sections()))})",
                          "params.yaml")
    for parse in PARSERS.values():
        parse(params)
    return sorted(params)
