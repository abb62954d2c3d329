"""The params sections several stages read: ``seed``, ``device``, ``num_threads``, ``dataset`` and ``report``.

One typed schema (:class:`SharedParams`, strict like every section: unknown keys and wrong types are errors naming
the key) replaces the checks each stage made by hand. A stage reads only the keys its dvc.yaml entry declares
(``params:``), so that a change to another key reruns nothing and the keys it reads stay exactly the declared
ones (tests/test_params_recording.py, tests/test_e2e.py): :func:`shared_params` takes those dotted keys
(``"seed"``, ``"dataset.root"``, ``"dataset"`` for the whole section) and converts and checks only them; an
unknown key of a section is reported all the same (listing a section's keys reads none of its values). A field
not asked for keeps its default (``None`` for the dataset's and the report's keys).

``motionhint check-params`` (motionhint.check_params) validates every key of the five sections together with
the other sections of a profile's params.
"""

from __future__ import annotations

import dataclasses
import re
import typing
from typing import Any

from motionhint.config import DEFAULT_PARAMS, _convert, from_dict, require
from motionhint.errors import ParamsError

SECTIONS = ("seed", "device", "num_threads", "dataset", "report")
INTRINSICS_MODES = ("calib", "monodepth2")      # dataset.intrinsics (motionhint.splits.INTRINSICS, the same)
_DEVICE = re.compile(r"auto|cpu|cuda(:\d+)?|mps")


def _check_sequences(value: list[str] | None, where: str) -> None:
    if value is None:
        return
    require(len(value) > 0, where, "expected a non-empty list of sequence names")
    require(len(set(value)) == len(value), where, "sequences must be distinct")
    require(all(bool(s) for s in value), where, "a sequence name is empty")


@dataclasses.dataclass(frozen=True)
class DatasetParams:
    """``dataset``: the dataset every training and evaluation stage reads (KITTI odometry layout)."""

    root: str | None = None                   # the dataset folder
    train_sequences: list[str] | None = None  # phase 1 and phase 3 train on these
    test_sequences: list[str] | None = None   # the evaluation's (and PPnet's test) sequences
    # MonoDepth2's sample list (``<folder> <frame> <side>`` lines, l = image_2, r = image_3): phases 1 and 3
    # train on its samples only, both cameras; null: every frame of camera 2 (motionhint.splits)
    split_file: str | None = None
    # the camera matrices: calib (each sequence's calib.txt) | monodepth2 (MonoDepth2's fixed K), one mode for
    # every system or a mapping {system: mode} (a system it does not name: calib); null: calib
    intrinsics: str | dict[str, str] | None = None

    def validate(self, where: str) -> None:
        if self.root is not None:
            require(bool(self.root), f"{where}.root", "expected a folder path, got ''")
        _check_sequences(self.train_sequences, f"{where}.train_sequences")
        _check_sequences(self.test_sequences, f"{where}.test_sequences")
        if self.split_file is not None:
            require(bool(self.split_file), f"{where}.split_file", "expected a file path or null, got ''")
        modes = ({"": self.intrinsics} if isinstance(self.intrinsics, str)
                 else dict(self.intrinsics or {}))
        for system, mode in modes.items():
            key = f"{where}.intrinsics" + (f".{system}" if system else "")
            require(mode in INTRINSICS_MODES, key, f"must be one of {', '.join(INTRINSICS_MODES)}, got {mode!r}")
        if isinstance(self.intrinsics, dict):
            systems = ("monodepth2", "scdepth")
            unknown = sorted(set(self.intrinsics) - set(systems))
            require(not unknown, f"{where}.intrinsics", f"unknown system(s) {unknown} (known: {', '.join(systems)})")


@dataclasses.dataclass(frozen=True)
class ReportParams:
    """``report``: the paper's tables (the report stage) and the reports' index (the figures stage)."""

    out: str = "reports"                          # folder of the tables, figures and README.md
    metrics_dir: str = "metrics/eval"             # where the rows' evaluation metrics are
    finetune_metrics_dir: str = "metrics/finetune"   # where the rows' fine-tune records are (label diagnostics)
    profile: str = "default"                      # named in the tables' captions
    tables: dict[str, list[str]] | None = None    # table name -> its rows (ablation names), in order

    def validate(self, where: str) -> None:
        if self.tables is not None:
            require(bool(self.tables), f"{where}.tables", "at least one table is needed")
            for name, rows in self.tables.items():
                require(len(rows) >= 1, f"{where}.tables.{name}", "a table needs at least one row")


@dataclasses.dataclass(frozen=True)
class SharedParams:
    seed: int = 0                  # every random draw starts from it
    device: str = "auto"           # auto (CUDA when present) | cpu | cuda | cuda:N | mps
    num_threads: int = 0           # torch intra-op threads; 0 = torch's default
    dataset: DatasetParams = DatasetParams()
    report: ReportParams = ReportParams()

    def validate(self, where: str = "") -> None:
        require(self.seed >= 0, "seed", f"expected a non-negative integer, got {self.seed}")
        require(bool(_DEVICE.fullmatch(self.device)), "device",
                f"expected auto, cpu, cuda, cuda:N or mps, got {self.device!r}")
        require(self.num_threads >= 0, "num_threads", f"expected 0 (torch's default) or more, got {self.num_threads}")


# keys a stage must have when it asks for them (the others have a default)
_REQUIRED = {"dataset.root", "dataset.train_sequences", "dataset.test_sequences", "report.tables"}


def _section(cls: type, data: Any, wanted: set[str] | None, where: str) -> Any:
    """``cls`` from mapping ``data``, converting only the fields in ``wanted`` (None: all of them)."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ParamsError(f"{where}: expected a mapping, got {data!r}", DEFAULT_PARAMS)
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(data) - set(names))          # the keys only: no value is read
    if unknown:
        raise ParamsError(f"{where}: unknown key{'s' if len(unknown) > 1 else ''} {', '.join(map(repr, unknown))} "
                          f"(known: {', '.join(sorted(names))})", DEFAULT_PARAMS)
    picked = {}
    for name in names if wanted is None else [n for n in names if n in wanted]:
        if name in data:
            picked[name] = data[name]
        elif f"{where}.{name}" in _REQUIRED:
            raise ParamsError(f"{where}: missing required key '{name}'", DEFAULT_PARAMS)
    return from_dict(cls, picked, where)


def shared_params(params: dict[str, Any], *keys: str) -> SharedParams:
    """The shared sections of ``params`` that ``keys`` name (dotted, as in dvc.yaml), converted and checked.

    ``shared_params(params, "seed", "dataset.root", "dataset.test_sequences")``; without keys: every one of them
    (what ``motionhint check-params`` does). Raises a ParamsError naming the key."""
    keys = keys or SECTIONS
    wanted: dict[str, set[str] | None] = {}
    for key in keys:
        top, _, sub = key.partition(".")
        if top not in SECTIONS:
            raise ValueError(f"{key}: not a shared params key (shared: {', '.join(SECTIONS)})")
        if not sub or wanted.get(top, set()) is None:
            wanted[top] = None
        else:
            wanted.setdefault(top, set()).add(sub)   # type: ignore[union-attr]
    hints = typing.get_type_hints(SharedParams)
    values: dict[str, Any] = {}
    for top, subs in wanted.items():
        if top in ("dataset", "report"):
            values[top] = _section(hints[top], params.get(top), subs, top)
        elif top in params:
            values[top] = _convert(hints[top], params[top], top)
    shared = SharedParams(**values)
    shared.validate()
    return shared
