"""The paper's tables rebuilt from the pipeline's metrics, beside the paper's own numbers.

Pure functions build a :class:`Table` (numbers, ranks, relative ATE changes); ``to_markdown`` and ``to_latex``
render it. File reading lives in :func:`load_table_inputs`; stages/report.py only wires them together.

Several seeds. Where a row's evaluation holds ``over_seeds`` (``finetune.seeds`` with more than one seed), a
cell shows ``mean ± std`` over the seeds (:func:`seed_statistics`: the sample standard deviation, ``ddof=1``),
ranks and the relative ATE change use the means, and a change is marked ``*`` when it exceeds the seed-to-seed
spread: ``|mean_row - mean_baseline| > std_row + std_baseline`` (the two ``mean ± std`` intervals do not
overlap). With one seed the tables are as before.

Additions. A row the paper's table does not list (e.g. ``monodepth2-cv_hint``, the constant-velocity hint) is
shown after the paper's rows, labelled from :data:`ADDED_ROWS` and marked as an addition; it is not ranked
(the ranks stay those among the paper's rows) and has no line in the paper's block.

Paired verdicts. With several seeds the tables also carry, under the paper's block, each row's paired change of
the ATE against the same seed's baseline (and each PPnet row's against the same seed's constant-velocity hint row,
where the table holds it), with its 95 % Student-t interval over seeds and the verdict word the interval supports
(:mod:`motionhint.reporting.verdict`; :func:`verdict_markdown`, :func:`verdict_latex`). The per-seed ATEs come from the
evaluation records' ``seeds`` (:func:`load_seed_ates`).
"""

from __future__ import annotations

import dataclasses
import math
from importlib import resources
from pathlib import Path
from typing import Any, Sequence

import yaml

from motionhint.errors import FormatError
from motionhint.seeds import SEED_METRICS, over_seeds, seed_statistics  # noqa: F401

METRICS = ("t_err_pct", "r_err_deg_per_100m", "ate_m")
METRIC_HEADERS = {"t_err_pct": "t_err (%)", "r_err_deg_per_100m": "r_err (°/100m)", "ate_m": "ATE (m)"}
METRIC_LATEX = {"t_err_pct": r"$t_{err}(\%)$", "r_err_deg_per_100m": r"$r_{err}(^\circ/100m)$", "ate_m": "ATE(m)"}

# rows beyond the paper: their labels (a row not listed here is labelled by its key)
ADDED_ROWS = {
    "monodepth2-cv_hint": "MonoDepth2 + constant-velocity hint (no PPnet)",
    "scdepth-cv_hint": "SC-Depth + constant-velocity hint (no PPnet)",
}
ADDITION_MARK = "[addition]"


@dataclasses.dataclass
class Row:
    key: str
    label: str
    mh: bool
    values: dict[str, list[float | None]]       # sequence -> [t_err, r_err, ate]
    rank: dict[str, list[int | None]]            # sequence -> rank per metric (1 = best), None if missing
    ate_change_pct: dict[str, float | None]      # sequence -> relative ATE change vs the baseline row
    added: bool = False                          # not in the paper's table (shown marked, not ranked)
    std: dict[str, list[float | None]] = dataclasses.field(default_factory=dict)   # seq -> std over seeds
    n_seeds: int = 1
    exceeds_spread: dict[str, bool | None] = dataclasses.field(default_factory=dict)  # seq -> ATE change > spread


@dataclasses.dataclass
class Table:
    name: str
    title: str
    sequences: list[str]
    rows: list[Row]
    paper_rows: list[Row]
    caption: str


def paper_numbers() -> dict[str, Any]:
    text = resources.files("motionhint").joinpath("paper_numbers.yaml").read_text(encoding="utf-8")
    return yaml.safe_load(text)


def _ranks(rows: list[Row], sequences: Sequence[str]) -> None:
    ranked = [r for r in rows if not r.added]
    for seq in sequences:
        for m in range(len(METRICS)):
            vals = sorted({r.values[seq][m] for r in ranked if r.values.get(seq) and r.values[seq][m] is not None})
            for r in rows:
                v = r.values.get(seq, [None] * 3)[m] if r.values.get(seq) else None
                r.rank.setdefault(seq, [None] * len(METRICS))
                r.rank[seq][m] = None if v is None or r.added else vals.index(v) + 1


def _changes(rows: list[Row], sequences: Sequence[str]) -> None:
    if not rows:
        return
    base = rows[0]
    for r in rows:
        for seq in sequences:
            b = base.values.get(seq)
            v = r.values.get(seq)
            if r is base or not b or not v or b[2] in (None, 0) or v[2] is None:
                r.ate_change_pct[seq] = None if r is not base else 0.0
                r.exceeds_spread[seq] = None
            else:
                r.ate_change_pct[seq] = 100.0 * (v[2] - b[2]) / b[2]
                sb, sr = (base.std.get(seq) or [None] * 3)[2], (r.std.get(seq) or [None] * 3)[2]
                r.exceeds_spread[seq] = None if sb is None or sr is None else abs(v[2] - b[2]) > sb + sr


def build_table(name: str, row_keys: Sequence[str], measured: dict[str, dict[str, dict[str, Any]]],
                sequences: Sequence[str] = ("09", "10"), caption: str = "",
                paper: dict[str, Any] | None = None) -> Table:
    """``measured[row][seq]`` holds an evaluation's metrics (``t_err_pct``, ``r_err_deg_per_100m``, ``ate_m``),
    over several seeds their means, with ``std`` (a mapping metric -> std) and ``n_seeds`` beside them.

    The first row is the baseline of the relative ATE change. Ranks are per column (lower is better) among
    the paper's rows; rows the paper lacks come after them as additions.
    """
    paper = paper or paper_numbers()
    spec = paper["tables"].get(name, {"title": name, "rows": {}})
    keys = [k for k in row_keys if k in spec["rows"]] + [k for k in row_keys if k not in spec["rows"]]
    rows, prow = [], []
    for key in keys:
        added = key not in spec["rows"]
        meta = spec["rows"].get(key) or {"label": ADDED_ROWS.get(key, key), "mh": "baseline" not in key}
        vals, std, n_seeds = {}, {}, 1
        for seq in sequences:
            m = (measured.get(key) or {}).get(seq)
            vals[seq] = None if m is None else [_num(m.get(k)) for k in METRICS]
            if m is not None and isinstance(m.get("std"), dict):
                std[seq] = [_num(m["std"].get(k)) for k in METRICS]
                n_seeds = max(n_seeds, int(m.get("n_seeds") or 1))
        rows.append(Row(key, meta["label"], bool(meta.get("mh")), vals, {}, {}, added, std, n_seeds))
        if added:
            continue
        pvals = {seq: (list(meta[seq]) if meta.get(seq) else [None, None, None]) for seq in sequences}
        prow.append(Row(key, meta["label"], bool(meta.get("mh")), pvals, {}, {}))
    for group in (rows, prow):
        _ranks(group, sequences)
        _changes(group, sequences)
    return Table(name, spec.get("title", name), list(sequences), rows, prow, caption)


def _num(v: Any) -> float | None:
    if v is None:
        return None
    v = float(v)
    return None if math.isnan(v) or math.isinf(v) else v


def _fmt(v: float | None, digits: int = 3) -> str:
    return "×" if v is None else f"{v:.{digits}f}"


def _pct(v: float | None, exceeds: bool | None = None) -> str:
    return "–" if v is None else f"{v:+.1f}%" + ("*" if exceeds else "")


def _md_cell(v: float | None, rank: int | None, sd: float | None = None) -> str:
    s = _fmt(v)
    if rank == 1:
        s = f"**{s}**"
    elif rank == 2:
        s = f"<u>{s}</u>"
    return s if sd is None or v is None else f"{s} ± {sd:.3f}"


def _label(r: Row) -> str:
    return f"{r.label} {ADDITION_MARK}" if r.added else r.label


def _seeds_of(rows: list[Row]) -> int:
    return max((r.n_seeds for r in rows), default=1)


def _md_block(table: Table, rows: list[Row], heading: str) -> list[str]:
    seqs = table.sequences
    head = ["Method", "MH"] + [f"{s} {METRIC_HEADERS[m]}" for s in seqs for m in METRICS] + \
           [f"{s} ΔATE" for s in seqs]
    lines = [f"#### {heading}", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [_label(r), "✓" if r.mh else ""]
        for s in seqs:
            vals = r.values.get(s) or [None] * 3
            ranks = r.rank.get(s) or [None] * 3
            sds = r.std.get(s) or [None] * 3
            cells += [_md_cell(v, k, d) for v, k, d in zip(vals, ranks, sds)]
        cells += [_pct(r.ate_change_pct.get(s), r.exceeds_spread.get(s)) for s in seqs]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def _notes(table: Table) -> list[str]:
    """The sentences under a table about seeds and additions (none for a single-seed table of paper rows)."""
    notes = []
    n = _seeds_of(table.rows)
    if n > 1:
        notes.append(f"This pipeline's cells are mean ± std over {n} fine-tuning seeds (sample std); ranks and "
                     "ΔATE use the means; * = the ATE change exceeds the seed-to-seed spread (|mean - "
                     "baseline mean| > std + baseline std). The paired change over seeds, with its 95 % "
                     "interval and verdict, is the statistic to read (its block under the paper's).")
    if any(r.added for r in table.rows):
        notes.append(f"{ADDITION_MARK} = a row beyond the paper (not ranked; the paper has no number for it).")
    return notes


def to_markdown(table: Table, source_note: str = "") -> str:
    out = [f"### {table.title}", ""]
    if source_note:
        out += [source_note, ""]
    out += _md_block(table, table.rows, "This pipeline")
    out += [""]
    out += _md_block(table, table.paper_rows, "The paper (KITTI)")
    out += ["", "Best of each column in **bold**, second <u>underlined</u>; × = no number (the paper: did not "
                "converge); ΔATE = relative ATE change against the first row (negative = better)."]
    out += [line for note in _notes(table) for line in ("", note)]
    if table.caption:
        out += ["", table.caption]
    return "\n".join(out) + "\n"


# what each fine-tune records about its labels (metrics/finetune/<row>.json), shown under the tables: the
# labelled share, how accurate the labels were against the SSM-VO's own predictions, and MLRA's weights
DIAGNOSTIC_COLUMNS = (
    ("labelled", "labelled_share", 100.0, 0, " %"),
    ("mean confidence", "mean_confidence", 1.0, 3, ""),
    ("label / pred. (t)", "label_diagnostics.labelled.label_to_pred_t", 1.0, 2, ""),
    ("label / pred. (r)", "label_diagnostics.labelled.label_to_pred_r", 1.0, 2, ""),
    ("motion weight", "mlra_weights.1", 1.0, 3, ""),
    ("motion share of the loss", "motion_loss_share", 100.0, 1, " %"),
)


def _record_value(record: dict[str, Any], dotted: str) -> float | None:
    v: Any = record
    for part in dotted.split("."):
        if isinstance(v, list):
            v = v[int(part)] if part.isdigit() and int(part) < len(v) else None
        elif isinstance(v, dict):
            v = v.get(part)
        else:
            return None
    return _num(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else None


def diagnostics_markdown(table: Table, records: dict[str, dict[str, Any] | None]) -> str:
    """A Markdown block of what each row's fine-tune recorded about its labels (``records[row]``: the row's
    ``metrics/finetune/<row>.json``; None or absent: no line). With several seeds (the record's ``seeds``) each
    cell is the mean ± std over them. ``label / pred.`` is the RMS error of the pseudo labels over that of the
    SSM-VO's own predictions on the same labelled pairs, both against the ground truth after a per-sequence
    scale: above 1 the label is less accurate than the prediction it pulls on. Empty where no row has a record."""
    lines = []
    for r in table.rows:
        rec = records.get(r.key)
        if not rec:
            continue
        per_seed = list((rec.get("seeds") or {"": rec}).values())
        labelled = any(_record_value(x, "labelled_share") for x in per_seed)   # a baseline's figures are all "–"
        cells = [_label(r)]
        for _, key, scale, digits, unit in DIAGNOSTIC_COLUMNS:
            st = seed_statistics([_record_value(x, key) for x in per_seed])
            if st["mean"] is None or not (labelled or key == "labelled_share"):
                cells.append("–")
                continue
            text = f"{st['mean'] * scale:.{digits}f}"
            if st["std"] is not None:
                text += f" ± {st['std'] * scale:.{digits}f}"
            cells.append(text + unit)
        lines.append("| " + " | ".join(cells) + " |")
    if not lines:
        return ""
    head = ["Method"] + [c[0] for c in DIAGNOSTIC_COLUMNS]
    return "\n".join([
        "#### What the fine-tunes record about their labels", "",
        "| " + " | ".join(head) + " |", "|" + "---|" * len(head), *lines, "",
        "labelled = share of training samples with a motion loss; label / pred. = RMS error of the pseudo labels "
        "over that of the SSM-VO's own predictions on the same labelled pairs (translation, rotation), both against "
        "the ground truth after a per-sequence scale: above 1 the labels are less accurate than the predictions "
        "they pull on (a row with metric ground-truth labels compares them in the predictions' scale); motion "
        "weight = MLRA's weight of the motion loss at the end (1 without MLRA); "
        "from metrics/finetune/<row>.json."]) + "\n"


def load_finetune_records(metrics_dir: Path, row_keys: Sequence[str]) -> dict[str, dict[str, Any] | None]:
    """Read ``metrics_dir/<row>.json`` (the finetune stage's record) for every row; None where it is absent."""
    from motionhint.fileio import read_json

    out: dict[str, dict[str, Any] | None] = {}
    for key in row_keys:
        path = metrics_dir / f"{key}.json"
        if not path.exists():
            out[key] = None
            continue
        data = read_json(path)
        if not isinstance(data, dict):
            raise FormatError("expected a JSON object (a fine-tune's record)", path)
        out[key] = data
    return out


def _tex_cell(v: float | None, rank: int | None, sd: float | None = None) -> str:
    s = r"$\times$" if v is None else f"{v:.3f}"
    if rank == 1:
        s = rf"\textbf{{{s}}}"
    elif rank == 2:
        s = rf"\underline{{{s}}}"
    return s if sd is None or v is None else rf"{s}{{\scriptsize$\pm${sd:.3f}}}"


def _tex_escape(s: str) -> str:
    return s.replace("&", r"\&").replace("%", r"\%").replace("_", r"\_").replace("#", r"\#")


def to_latex(table: Table, source_note: str = "") -> str:
    seqs = table.sequences
    ncol = 2 + 3 * len(seqs) + len(seqs)
    notes = " ".join(_notes(table))
    for a, b in (("±", r"$\pm$"), ("|", "$|$"), (">", "$>$"), ("Δ", r"$\Delta$")):
        notes = notes.replace(a, b)
    lines = [r"\begin{table*}[t]", r"\centering",
             rf"\caption{{{_tex_escape(table.title)}. {_tex_escape(source_note)}"
             + (f" {_tex_escape(notes)}" if notes else "") + "}",
             r"\resizebox{\textwidth}{!}{",
             r"\begin{tabular}{l|c|" + "|".join(["ccc"] * len(seqs)) + "|" + "c" * len(seqs) + "}", r"\hline",
             r"\multirow{2}{*}{Methods} & \multirow{2}{*}{MH} & " +
             " & ".join(rf"\multicolumn{{3}}{{c|}}{{Seq. {s}}}" for s in seqs) + " & " +
             rf"\multicolumn{{{len(seqs)}}}{{c}}{{$\Delta$ATE}} \\",
             " & & " + " & ".join(METRIC_LATEX[m] for _ in seqs for m in METRICS) + " & " +
             " & ".join(seqs) + r" \\ \hline"]
    for heading, rows in (("This pipeline", table.rows), ("The paper (KITTI)", table.paper_rows)):
        lines.append(rf"\multicolumn{{{ncol}}}{{l}}{{\emph{{{heading}}}}} \\ \hline")
        for r in rows:
            cells = [_tex_escape(_label(r)), r"$\surd$" if r.mh else ""]
            for s in seqs:
                vals = r.values.get(s) or [None] * 3
                ranks = r.rank.get(s) or [None] * 3
                sds = r.std.get(s) or [None] * 3
                cells += [_tex_cell(v, k, d) for v, k, d in zip(vals, ranks, sds)]
            cells += [_tex_escape(_pct(r.ate_change_pct.get(s), r.exceeds_spread.get(s))) for s in seqs]
            lines.append(" & ".join(cells) + r" \\")
        lines.append(r"\hline")
    lines += [r"\end{tabular}", "}", rf"\label{{tab:{table.name}}}", r"\end{table*}"]
    return "\n".join(lines) + "\n"


def load_table_inputs(metrics_dir: Path, row_keys: Sequence[str]) -> dict[str, dict[str, dict[str, Any]]]:
    """Read ``metrics_dir/<row>.json`` (the evaluate stage's output) for every row.

    An evaluation of several seeds (``over_seeds``: ``{"seeds": [...], "sequences": {seq: {metric: {"mean",
    "std", "n"}}}}``) gives each sequence the means with ``std`` and ``n_seeds`` beside them; otherwise the
    sequence's metrics as they are.
    """
    from motionhint.fileio import read_json

    out = {}
    for key in row_keys:
        path = metrics_dir / f"{key}.json"
        if not path.exists():
            raise FormatError(f"metrics of row '{key}' not found (run `dvc repro evaluate@{key}`)", path)
        data = read_json(path)
        seqs = data.get("sequences")
        if not isinstance(seqs, dict):
            raise FormatError("expected a 'sequences' mapping of per-sequence metrics", path)
        over = data.get("over_seeds")
        if over is not None:
            seqs = _over_seeds(over, path)
        out[key] = seqs
    return out


def _over_seeds(over: Any, path: Path) -> dict[str, dict[str, Any]]:
    if not isinstance(over, dict) or not isinstance(over.get("sequences"), dict) \
            or not isinstance(over.get("seeds"), list):
        raise FormatError("'over_seeds' must hold 'seeds' (a list) and 'sequences' (per-sequence statistics)", path)
    out: dict[str, dict[str, Any]] = {}
    for seq, stats in over["sequences"].items():
        if not isinstance(stats, dict):
            raise FormatError(f"over_seeds.sequences.{seq}: expected a mapping of metric statistics", path)
        row: dict[str, Any] = {"std": {}, "n_seeds": len(over["seeds"])}
        for m in METRICS:
            st = stats.get(m)
            if not isinstance(st, dict) or "mean" not in st or "std" not in st:
                raise FormatError(f"over_seeds.sequences.{seq}.{m}: expected {{mean, std, n}}", path)
            row[m], row["std"][m] = st["mean"], st["std"]
        out[seq] = row
    return out


def reports_index(tables: dict[str, list[str]], figures: dict[str, str], data_note: str,
                  profile: str, pipeline: str) -> str:
    """The text of reports/README.md: what each file is and which data and profile produced it."""
    lines = ["# Reports", "",
             f"Produced by `dvc repro` ({pipeline}) with the **{profile}** profile on {data_note}.", "",
             "Numbers on the embedded synthetic benchmark are not comparable with the paper's KITTI numbers; "
             "each table shows both, and the relative ATE change against the baseline is what carries over.", "",
             "## Tables", ""]
    titles = {k: v.get("title", k) for k, v in paper_numbers()["tables"].items()}
    for name, rows in tables.items():
        lines.append(f"- [{titles.get(name, name)}]({name}.md) ([LaTeX]({name}.tex)): rows "
                     + ", ".join(f"`{r}`" for r in rows))
    lines += ["", "## Figures", ""]
    for path, what in figures.items():
        lines.append(f"- [{Path(path).name}]({path}): {what}")
    lines += ["", "The per-stage metrics are in `metrics/` (`dvc metrics show`), the plot data in `plots/` "
                  "(`dvc plots show`), and every run in MLflow (`make ui`)."]
    return "\n".join(lines) + "\n"


# ---- paired verdicts over seeds (motionhint.reporting.verdict) ----------------------------------------------------------------

def row_label(key: str, paper: dict[str, Any] | None = None) -> str:
    """A row's label: the paper's (from whichever of its tables lists the row), else :data:`ADDED_ROWS`'s."""
    paper = paper or paper_numbers()
    for spec in paper["tables"].values():
        meta = (spec.get("rows") or {}).get(key)
        if meta and meta.get("label"):
            return str(meta["label"])
    return ADDED_ROWS.get(key, key)


def load_seed_ates(metrics_dir: Path, row_keys: Sequence[str]) -> dict[str, dict[str, dict[str, float | None]]]:
    """``{row: {seed: {seq: ATE}}}`` from ``metrics_dir/<row>.json`` (the evaluate stage's record): every seed's
    under its ``seeds`` (an evaluation of several seeds), else the record's own sequences under the seed ``"-"``
    (one seed: the rows of one pipeline run share it). A row whose file is absent is left out."""
    from motionhint.fileio import read_json

    out: dict[str, dict[str, dict[str, float | None]]] = {}
    for key in row_keys:
        path = metrics_dir / f"{key}.json"
        if not path.exists():
            continue
        data = read_json(path)
        if not isinstance(data, dict):
            raise FormatError("expected a JSON object (an evaluation record)", path)
        seeds = data.get("seeds")
        if seeds is None:
            seeds = {"-": {"sequences": data.get("sequences")}}
        if not isinstance(seeds, dict):
            raise FormatError("'seeds' must map each seed to its record ({'sequences': ...})", path)
        out[key] = {}
        for seed, rec in seeds.items():
            seqs = rec.get("sequences") if isinstance(rec, dict) else None
            if not isinstance(seqs, dict):
                where = "sequences" if seed == "-" else f"seeds.{seed}.sequences"
                raise FormatError(f"{where}: expected a mapping of per-sequence metrics", path)
            out[key][str(seed)] = {seq: _num(m.get("ate_m")) if isinstance(m, dict) else None
                                   for seq, m in seqs.items()}
    return out


def record_roles(records: dict[str, dict[str, Any] | None], path: Path | None = None) -> dict[str, Any]:
    """Each row's :class:`motionhint.reporting.verdict.RowRole` from its fine-tune record's ``row`` (system, ppnet,
    motion_loss, label_source; what the finetune stage writes); a row without a record or without ``row`` (a
    record from before it) gets none, and so no comparison."""
    from motionhint.reporting.verdict import row_roles

    blocks = {k: rec["row"] for k, rec in records.items() if isinstance(rec, dict) and rec.get("row") is not None}
    for key, block in blocks.items():
        if not isinstance(block, dict) or not isinstance(block.get("system"), str):
            raise FormatError("'row' must be a mapping with the row's 'system' (and ppnet, motion_loss, label_source)",
                              (path or Path(".")) / f"{key}.json")
    return row_roles(blocks)


def several_seeds(seed_ates: dict[str, dict[str, Any]]) -> bool:
    """Whether any row has more than one seed (else the verdict blocks are left out: one seed decides nothing)."""
    return any(len(v) > 1 for v in seed_ates.values())


def _ci(pc: Any, digits: int = 1) -> str:
    iv = pc.interval
    if iv.mean is None:
        return "–"
    text = f"{iv.mean:+.{digits}f} %"
    return text if iv.lo is None else f"{text} [{iv.lo:+.{digits}f}, {iv.hi:+.{digits}f}]"


VERDICT_NOTE = ("Paired: for every seed the row's ATE against the same seed's reference row, (row_s − ref_s) / "
                "ref_s (the seed fixes the batches and augmentation both rows saw, so a seed that helps or hurts "
                "every row cancels); mean over the seeds with its 95 % Student-t interval (mean ± t(0.975, n−1) · "
                "sd / √n, sd the sample std). Verdict (on the summed ATE): **lower** / **higher** = the whole "
                "interval lies below / above 0; not distinguishable = it holds 0. Against the constant-velocity "
                "hint: what PPnet adds over the simplest motion model.")


VERDICT_NOTE_TEX = (r"Paired: for every seed the row's ATE against the same seed's reference row, "
                    r"$(\mathrm{row}_s - \mathrm{ref}_s) / \mathrm{ref}_s$; mean over the $n$ seeds with its 95\% "
                    r"Student-t interval ($\pm t_{0.975,n-1}\,\mathrm{sd}/\sqrt{n}$). Verdict (summed ATE): lower / "
                    r"higher = the whole interval below / above 0; not distinguishable = it holds 0.")


def verdict_rows(comps: Sequence[dict[str, Any]], sequences: Sequence[str],
                 labels: dict[str, str] | None = None) -> list[list[str]]:
    """One row of cells per comparison: method, reference, seeds, the change per sequence and summed, verdict."""
    from motionhint.reporting.verdict import HIGHER, LOWER, SUM

    labels = labels or {}
    rows = []
    for c in comps:
        s = c[SUM]
        word = f"**{s.verdict}**" if s.verdict in (LOWER, HIGHER) else s.verdict
        ref = labels.get(s.reference, row_label(s.reference))
        rows.append([labels.get(s.row, row_label(s.row)), ref, str(s.interval.n)]
                    + [_ci(c[q]) for q in sequences] + [_ci(s), word])
    return rows


def verdict_markdown(comps: Sequence[dict[str, Any]], sequences: Sequence[str],
                     labels: dict[str, str] | None = None, heading: str = "####") -> str:
    """The Markdown block of paired changes (:func:`motionhint.reporting.verdict.comparisons`); empty for none."""
    if not comps:
        return ""
    head = ["Method", "against", "seeds"] + [f"{q} ΔATE" for q in sequences] + ["summed ΔATE", "verdict"]
    lines = [f"{heading} Paired change of the ATE over seeds (95 % Student-t interval)", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(r) + " |" for r in verdict_rows(comps, sequences, labels)]
    missing = sorted({f"{c['sum'].row} against {c['sum'].reference}: seed(s) {', '.join(c['sum'].missing)}"
                      for c in comps if c["sum"].missing})
    lines += ["", VERDICT_NOTE]
    if missing:
        lines += ["", "Not paired (one of the two rows lacks the seed): " + "; ".join(missing) + "."]
    return "\n".join(lines) + "\n"


def verdict_latex(comps: Sequence[dict[str, Any]], sequences: Sequence[str], name: str,
                  labels: dict[str, str] | None = None) -> str:
    """The paired changes as a LaTeX table (empty for none)."""
    if not comps:
        return ""
    cols = 3 + len(sequences) + 2
    note = VERDICT_NOTE_TEX
    lines = [r"\begin{table*}[t]", r"\centering",
             rf"\caption{{Paired change of the ATE over seeds (95\% Student-t interval). {note}}}",
             r"\resizebox{\textwidth}{!}{", r"\begin{tabular}{l|l|c|" + "c" * (cols - 3) + "}", r"\hline",
             " & ".join(["Method", "Against", "Seeds"] + [rf"$\Delta$ATE {q}" for q in sequences]
                        + [r"$\Delta$ATE summed", "Verdict"]) + r" \\ \hline"]
    for r in verdict_rows(comps, sequences, labels):
        cells = [_tex_escape(c.replace("**", "")) for c in r]
        if r[-1].startswith("**"):
            cells[-1] = rf"\textbf{{{cells[-1]}}}"
        lines.append(" & ".join(cells) + r" \\")
    lines += [r"\hline", r"\end{tabular}", "}", rf"\label{{tab:{name}-paired}}", r"\end{table*}"]
    return "\n".join(lines) + "\n"


def verdict_record(comps: Sequence[dict[str, Any]], sequences: Sequence[str]) -> dict[str, Any]:
    """``reports/verdict.json``: every comparison's per-seed changes, interval and verdict per quantity."""
    from motionhint.reporting.verdict import LEVEL, SUM

    return {"level": LEVEL, "interval": "student-t over seeds", "sequences": list(sequences),
            "comparisons": [{q: c[q].record() for q in (SUM, *sequences)} for c in comps]}


SYSTEM_NAMES = {"monodepth2": "MonoDepth2", "scdepth": "SC-Depth"}


def forest_panels(comps: Sequence[dict[str, Any]], roles: dict[str, Any], labels: dict[str, str] | None = None
                  ) -> list[tuple[str, list[dict[str, Any]]]]:
    """The forest plot's panels (:func:`motionhint.plots.forest_figure`): every row against its baseline, then
    (where any) every PPnet row against the constant-velocity hint; the summed ATE's paired change."""
    from motionhint.reporting.verdict import SUM

    labels = labels or {}
    panels: dict[str, list[dict[str, Any]]] = {}
    for c in comps:
        s = c[SUM]
        ref_kind = roles[s.reference].kind
        heading = "against the same seed's baseline" if ref_kind == "baseline" else \
            "PPnet rows against the same seed's constant-velocity hint"
        role = roles[s.row]
        panels.setdefault(heading, []).append({
            "label": labels.get(s.row, row_label(s.row)), "system": SYSTEM_NAMES.get(role.system, role.system),
            "mean": s.interval.mean, "lo": s.interval.lo, "hi": s.interval.hi, "n": s.interval.n,
            "cv": role.kind == "cv", "verdict": s.verdict})
    return list(panels.items())


def gain_points(comps: Sequence[dict[str, Any]], roles: dict[str, Any],
                records: dict[str, dict[str, Any] | None]) -> list[dict[str, Any]]:
    """Every (row, seed) fine-tune of a PPnet or constant-velocity row: its label / prediction error ratio
    (translation; ``records[row]``: the fine-tune record, one seed's at its top level, every seed's under
    ``seeds``) and its paired change of the summed ATE against the same seed's baseline. A seed without the
    ratio is left out; so are the rows with metric ground-truth labels (their ratio compares two scales)."""
    from motionhint.reporting.verdict import SUM

    out = []
    for c in comps:
        s = c[SUM]
        role = roles[s.row]
        if roles[s.reference].kind != "baseline" or role.kind not in ("ppnet", "cv"):
            continue
        rec = records.get(s.row) or {}
        per_seed = rec.get("seeds") or {"-": rec}
        for seed, change in s.per_seed.items():
            ratio = _record_value(per_seed.get(seed) or {}, "label_diagnostics.labelled.label_to_pred_t")
            if ratio is not None:
                out.append({"row": s.row, "seed": seed, "system": SYSTEM_NAMES.get(role.system, role.system),
                            "ratio": ratio, "change": change, "cv": role.kind == "cv"})
    return out
