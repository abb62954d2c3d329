"""Several fine-tuning seeds: where each seed's outputs lie and the statistics over seeds.

Pure layout and numerics (no torch): the fine-tune stage writes the layout, the evaluate and report stages read
it, so they depend on this small module rather than on the fine-tuner or the tables.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Sequence

from motionhint.errors import FormatError

__all__ = ["SEEDS_FILE", "seed_folder", "write_seed_index", "read_seed_folders", "seed_statistics",
           "SEED_METRICS", "over_seeds"]


SEEDS_FILE = "seeds.json"


def seed_folder(row_dir: str | Path, index: int, seed: int) -> Path:
    """Where the ``index``-th seed of a row writes: the first seed in ``row_dir`` itself (the single-seed
    layout, which the figures and every single-seed reader keep using), seed ``s`` after it in
    ``row_dir/seed-<s>/``."""
    return Path(row_dir) if index == 0 else Path(row_dir) / f"seed-{int(seed)}"


def write_seed_index(row_dir: str | Path, seeds: Sequence[int]) -> None:
    """``row_dir/seeds.json``: ``{"seeds": [...], "folders": {"<seed>": "<folder relative to row_dir>"}}``,
    written only for several seeds (a single-seed row's outputs are exactly those of before)."""
    from motionhint.fileio import write_json

    if len(seeds) > 1:
        write_json(Path(row_dir) / SEEDS_FILE, {
            "seeds": [int(s) for s in seeds],
            "folders": {str(s): str(seed_folder(".", i, s)) for i, s in enumerate(seeds)}})


def read_seed_folders(row_dir: str | Path) -> list[tuple[int, Path]]:
    """``[(seed, folder)]`` of a row's fine-tunes in order, from ``seeds.json``; ``[]`` where there is none (one
    seed: the row folder holds that fine-tune, as before)."""
    import json

    row_dir = Path(row_dir)
    path = row_dir / SEEDS_FILE
    if not path.is_file():
        return []
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        seeds = [int(s) for s in data["seeds"]]
        folders = [row_dir / data["folders"][str(s)] for s in seeds]
    except json.JSONDecodeError as e:
        raise FormatError(f"invalid JSON: {e.msg}", path, e.lineno) from None
    except (KeyError, TypeError, ValueError) as e:
        raise FormatError(f"expected {{'seeds': [...], 'folders': {{seed: folder}}}} ({type(e).__name__}: {e})",
                          path) from None
    for f in folders:
        if not f.is_dir():
            raise FormatError(f"lists the folder {f.name}, which does not exist", path)
    return list(zip(seeds, folders))


def seed_statistics(values: Sequence[float | None]) -> dict[str, Any]:
    """``{"mean", "std", "n"}`` of one metric over seeds: the values that exist (None, NaN and inf are left
    out); ``std`` is the sample standard deviation (``ddof=1``), None below two values; ``mean`` None for none."""
    vals = [float(v) for v in values if v is not None and math.isfinite(float(v))]
    n = len(vals)
    if n == 0:
        return {"mean": None, "std": None, "n": 0}
    mean = math.fsum(vals) / n
    std = math.sqrt(math.fsum((v - mean) ** 2 for v in vals) / (n - 1)) if n > 1 else None
    return {"mean": mean, "std": std, "n": n}


SEED_METRICS = ("t_err_pct", "r_err_deg_per_100m", "ate_m", "rpe_m", "rpe_deg")


def over_seeds(records: dict[int, dict[str, Any]]) -> dict[str, Any]:
    """``over_seeds`` of an evaluation of several seeds: ``records[seed]`` is one seed's evaluation record
    (``sequences`` and ``mean``); returns ``{"seeds": [...], "sequences": {seq: {metric: {"mean", "std", "n"}}},
    "mean": {metric: {...}}}`` (:func:`seed_statistics` of :data:`SEED_METRICS`)."""
    seeds = list(records)
    seqs = list(next(iter(records.values()))["sequences"]) if records else []
    out: dict[str, Any] = {"seeds": seeds, "sequences": {}, "mean": {}}
    for seq in seqs:
        out["sequences"][seq] = {m: seed_statistics([(r["sequences"].get(seq) or {}).get(m)
                                                     for r in records.values()]) for m in SEED_METRICS}
    out["mean"] = {m: seed_statistics([(r.get("mean") or {}).get(m) for r in records.values()])
                   for m in SEED_METRICS}
    return out
