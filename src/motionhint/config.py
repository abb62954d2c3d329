"""Strict params: ``params.yaml`` sections are turned into typed dataclasses.

Each module declares the dataclass of its own section; :func:`from_dict`
rejects unknown keys, wrong types and (through an optional ``validate(where)``
method) impossible values, with the dotted path of the key in the message, so
that a typo in ``params.yaml`` fails before any work starts.
"""

from __future__ import annotations

import atexit
import dataclasses
import hashlib
import json
import os
import sys
import types
import typing
from pathlib import Path
from typing import Any, Literal, TypeVar, Union, get_args, get_origin

import yaml

from motionhint.errors import ParamsError

T = TypeVar("T")

DEFAULT_PARAMS = "params.yaml"

# Set to a file path, every process that loads params appends one JSON line to it at exit:
# {"stage": $DVC_STAGE, "argv": [...], "cwd": ..., "params": <file>, "keys": [dotted keys whose values it read]}.
# tests/test_dag_params.py compares those keys with the params each dvc.yaml stage declares.
PARAMS_LOG_ENV = "MOTIONHINT_PARAMS_LOG"

# Reads from these modules are not recorded: they log params to MLflow (every key, flattened) and
# choose the tracking store, neither of which changes a stage's outputs.
_UNRECORDED_MODULES = ("motionhint.tracking",)


def load_params(path: str | Path = DEFAULT_PARAMS) -> dict[str, Any]:
    """Read a params file; YAML errors and non-mapping tops are reported with file and line."""
    path = Path(path)
    if not path.exists():
        raise ParamsError("params file not found", path)
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except yaml.YAMLError as e:
        line = getattr(getattr(e, "problem_mark", None), "line", None)
        raise ParamsError(f"invalid YAML: {getattr(e, 'problem', e)}", path,
                          None if line is None else line + 1) from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ParamsError("the top level must be a mapping", path)
    log = os.environ.get(PARAMS_LOG_ENV)
    if log:
        return _RecordedParams(data, "", _recorder(log, path))
    return data


class _Recorder:
    def __init__(self, log: str, params: Path) -> None:
        self.log, self.params, self.keys = log, str(params), set()
        atexit.register(self.write)

    def read(self, key: str) -> None:
        frame = sys._getframe(2)
        while frame is not None:
            if str(frame.f_globals.get("__name__", "")).startswith(_UNRECORDED_MODULES):
                return
            frame = frame.f_back
        self.keys.add(key)

    def write(self) -> None:
        line = json.dumps({"stage": os.environ.get("DVC_STAGE"), "argv": sys.argv, "cwd": os.getcwd(),
                           "params": self.params,
                           "keys": sorted(self.keys)}) + "\n"
        fd = os.open(self.log, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        try:
            os.write(fd, line.encode())     # one write of an O_APPEND file: lines of processes do not mix
        finally:
            os.close(fd)


_RECORDERS: dict[tuple[str, str], _Recorder] = {}


def _recorder(log: str, params: Path) -> _Recorder:
    key = (log, str(params))
    if key not in _RECORDERS:
        _RECORDERS[key] = _Recorder(log, params)
    return _RECORDERS[key]


class _RecordedParams(dict):
    """A params mapping that records the dotted key of every value read from it (mappings are walked into;
    a list, a scalar or an empty mapping is a value). Keys only tested (``in``) or listed, and keys that are
    absent (a default is used), are not recorded."""

    def __init__(self, data: dict, prefix: str, recorder: _Recorder) -> None:
        super().__init__()
        self._prefix, self._recorder = prefix, recorder
        for k, v in data.items():
            sub = f"{prefix}.{k}" if prefix else str(k)
            dict.__setitem__(self, k, _RecordedParams(v, sub, recorder) if isinstance(v, dict) else v)

    def __reduce_ex__(self, protocol: int):      # copies and pickles are plain dicts (all values read)
        return dict, (dict(self.items()),)

    def __getitem__(self, key: Any) -> Any:
        value = dict.__getitem__(self, key)
        if not isinstance(value, dict) or not value:       # an empty mapping is a value too
            self._recorder.read(f"{self._prefix}.{key}" if self._prefix else str(key))
        return value

    def get(self, key: Any, default: Any = None) -> Any:
        return self[key] if dict.__contains__(self, key) else default

    def __iter__(self):                           # not dict's own iterator: {**p} and dict(p) go through [] then
        return iter(list(dict.keys(self)))

    def items(self):
        return [(k, self[k]) for k in dict.keys(self)]

    def values(self):
        return [self[k] for k in dict.keys(self)]

    def copy(self) -> dict:
        return dict(self.items())


def get_section(params: dict[str, Any], dotted: str) -> Any:
    """``get_section(p, "ablations.monodepth2-baseline")``; a missing key is a ParamsError."""
    node: Any = params
    seen = []
    for part in dotted.split("."):
        seen.append(part)
        if not isinstance(node, dict) or part not in node:
            raise ParamsError(f"missing section '{'.'.join(seen)}'", DEFAULT_PARAMS)
        node = node[part]
    return node


def require(cond: bool, where: str, message: str) -> None:
    """Raise a ParamsError for ``where`` (a dotted key) unless ``cond`` holds."""
    if not cond:
        raise ParamsError(f"{where}: {message}", DEFAULT_PARAMS)


def _type_name(tp: Any) -> str:
    if isinstance(tp, type):
        return tp.__name__
    return str(tp).replace("typing.", "")


def _convert(tp: Any, value: Any, where: str) -> Any:
    origin = get_origin(tp)
    if tp is Any:
        return value
    if origin in (Union, types.UnionType):
        args = get_args(tp)
        if value is None and type(None) in args:
            return None
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _convert(arg, value, where)
            except ParamsError:
                continue
        raise ParamsError(f"{where}: expected {_type_name(tp)}, got {value!r}", DEFAULT_PARAMS)
    if origin is Literal:
        if value not in get_args(tp):
            choices = ", ".join(repr(a) for a in get_args(tp))
            raise ParamsError(f"{where}: must be one of {choices}, got {value!r}", DEFAULT_PARAMS)
        return value
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise ParamsError(f"{where}: expected a list, got {value!r}", DEFAULT_PARAMS)
        args = get_args(tp)
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                raise ParamsError(f"{where}: expected {len(args)} items, got {len(value)}", DEFAULT_PARAMS)
            return tuple(_convert(a, v, f"{where}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
        item = args[0] if args else Any
        out = [_convert(item, v, f"{where}[{i}]") for i, v in enumerate(value)]
        return tuple(out) if origin is tuple else out
    if origin is dict:
        if not isinstance(value, dict):
            raise ParamsError(f"{where}: expected a mapping, got {value!r}", DEFAULT_PARAMS)
        kt, vt = get_args(tp) or (Any, Any)
        return {_convert(kt, k, f"{where}") : _convert(vt, v, f"{where}.{k}") for k, v in value.items()}
    if dataclasses.is_dataclass(tp):
        return from_dict(tp, value, where)
    if tp is bool:
        if not isinstance(value, bool):
            raise ParamsError(f"{where}: expected true or false, got {value!r}", DEFAULT_PARAMS)
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ParamsError(f"{where}: expected an integer, got {value!r}", DEFAULT_PARAMS)
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ParamsError(f"{where}: expected a number, got {value!r}", DEFAULT_PARAMS)
        value = float(value)
        if value != value:
            raise ParamsError(f"{where}: NaN is not allowed", DEFAULT_PARAMS)
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ParamsError(f"{where}: expected a string, got {value!r}", DEFAULT_PARAMS)
        return value
    if isinstance(tp, type) and isinstance(value, tp):
        return value
    raise ParamsError(f"{where}: expected {_type_name(tp)}, got {value!r}", DEFAULT_PARAMS)


def from_dict(cls: type[T], data: Any, where: str) -> T:
    """Build dataclass ``cls`` from a params mapping; ``where`` is its dotted path for messages.

    Unknown keys are errors (with the known ones listed); missing keys take the
    dataclass defaults; a ``validate(self, where)`` method, if present, checks values.
    """
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ParamsError(f"{where}: expected a mapping, got {data!r}", DEFAULT_PARAMS)
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ParamsError(
            f"{where}: unknown key{'s' if len(unknown) > 1 else ''} {', '.join(map(repr, unknown))} "
            f"(known: {', '.join(sorted(fields))})", DEFAULT_PARAMS)
    kwargs = {}
    for name, f in fields.items():
        if name in data:
            kwargs[name] = _convert(hints[name], data[name], f"{where}.{name}")
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:  # type: ignore[misc]
            raise ParamsError(f"{where}: missing required key '{name}'", DEFAULT_PARAMS)
    obj = cls(**kwargs)
    validate = getattr(obj, "validate", None)
    if callable(validate):
        validate(where)
    return obj


def to_dict(obj: Any) -> Any:
    """A dataclass (or nested containers of them) as plain JSON-able data."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_dict(v) for v in obj]
    if isinstance(obj, dict):
        return {str(k): to_dict(v) for k, v in obj.items()}
    if isinstance(obj, Path):
        return str(obj)
    return obj


def params_hash(obj: Any) -> str:
    """A short stable hash of a params section (used to tag runs and name caches)."""
    blob = json.dumps(to_dict(obj), sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:12]


def flatten(d: Any, prefix: str = "") -> dict[str, Any]:
    """``{"a": {"b": 1}}`` -> ``{"a.b": 1}`` (lists are kept as their JSON text)."""
    out: dict[str, Any] = {}
    if isinstance(d, dict):
        for k, v in d.items():
            key = f"{prefix}.{k}" if prefix else str(k)
            out.update(flatten(v, key))
    elif isinstance(d, (list, tuple)):
        out[prefix] = json.dumps(to_dict(d))
    else:
        out[prefix] = d
    return out
