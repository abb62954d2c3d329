"""The paper's tables rebuilt from the pipeline's metrics, beside the paper's own numbers.

Pure functions build a :class:`Table` (numbers, ranks, relative ATE changes); ``to_markdown`` and ``to_latex``
render it. File reading lives in :func:`load_table_inputs`; stages/report.py only wires them together.
"""

from __future__ import annotations

import dataclasses
import math
from importlib import resources
from pathlib import Path
from typing import Any, Sequence

import yaml

from motionhint.errors import FormatError

METRICS = ("t_err_pct", "r_err_deg_per_100m", "ate_m")
METRIC_HEADERS = {"t_err_pct": "t_err (%)", "r_err_deg_per_100m": "r_err (°/100m)", "ate_m": "ATE (m)"}
METRIC_LATEX = {"t_err_pct": r"$t_{err}(\%)$", "r_err_deg_per_100m": r"$r_{err}(^\circ/100m)$", "ate_m": "ATE(m)"}


@dataclasses.dataclass
class Row:
    key: str
    label: str
    mh: bool
    values: dict[str, list[float | None]]       # sequence -> [t_err, r_err, ate]
    rank: dict[str, list[int | None]]            # sequence -> rank per metric (1 = best), None if missing
    ate_change_pct: dict[str, float | None]      # sequence -> relative ATE change vs the baseline row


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
    for seq in sequences:
        for m in range(len(METRICS)):
            vals = sorted({r.values[seq][m] for r in rows if r.values.get(seq) and r.values[seq][m] is not None})
            for r in rows:
                v = r.values.get(seq, [None] * 3)[m] if r.values.get(seq) else None
                r.rank.setdefault(seq, [None] * len(METRICS))
                r.rank[seq][m] = None if v is None else vals.index(v) + 1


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
            else:
                r.ate_change_pct[seq] = 100.0 * (v[2] - b[2]) / b[2]


def build_table(name: str, row_keys: Sequence[str], measured: dict[str, dict[str, dict[str, Any]]],
                sequences: Sequence[str] = ("09", "10"), caption: str = "",
                paper: dict[str, Any] | None = None) -> Table:
    """``measured[row][seq]`` holds an evaluation's metrics (``t_err_pct``, ``r_err_deg_per_100m``, ``ate_m``).

    The first row is the baseline of the relative ATE change. Ranks are per column (lower is better).
    """
    paper = paper or paper_numbers()
    spec = paper["tables"].get(name, {"title": name, "rows": {}})
    rows, prow = [], []
    for key in row_keys:
        meta = spec["rows"].get(key, {"label": key, "mh": "baseline" not in key})
        vals = {}
        for seq in sequences:
            m = (measured.get(key) or {}).get(seq)
            vals[seq] = None if m is None else [_num(m.get(k)) for k in METRICS]
        rows.append(Row(key, meta["label"], bool(meta.get("mh")), vals, {}, {}))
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


def _pct(v: float | None) -> str:
    return "–" if v is None else f"{v:+.1f}%"


def _md_cell(v: float | None, rank: int | None) -> str:
    s = _fmt(v)
    if rank == 1:
        return f"**{s}**"
    if rank == 2:
        return f"<u>{s}</u>"
    return s


def _md_block(table: Table, rows: list[Row], heading: str) -> list[str]:
    seqs = table.sequences
    head = ["Method", "MH"] + [f"{s} {METRIC_HEADERS[m]}" for s in seqs for m in METRICS] + \
           [f"{s} ΔATE" for s in seqs]
    lines = [f"#### {heading}", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [r.label, "✓" if r.mh else ""]
        for s in seqs:
            vals = r.values.get(s) or [None] * 3
            ranks = r.rank.get(s) or [None] * 3
            cells += [_md_cell(v, k) for v, k in zip(vals, ranks)]
        cells += [_pct(r.ate_change_pct.get(s)) for s in seqs]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def to_markdown(table: Table, source_note: str = "") -> str:
    out = [f"### {table.title}", ""]
    if source_note:
        out += [source_note, ""]
    out += _md_block(table, table.rows, "This pipeline")
    out += [""]
    out += _md_block(table, table.paper_rows, "The paper (KITTI)")
    out += ["", "Best of each column in **bold**, second <u>underlined</u>; × = no number (the paper: did not "
                "converge); ΔATE = relative ATE change against the first row (negative = better)."]
    if table.caption:
        out += ["", table.caption]
    return "\n".join(out) + "\n"


def _tex_cell(v: float | None, rank: int | None) -> str:
    s = r"$\times$" if v is None else f"{v:.3f}"
    if rank == 1:
        return rf"\textbf{{{s}}}"
    if rank == 2:
        return rf"\underline{{{s}}}"
    return s


def _tex_escape(s: str) -> str:
    return s.replace("&", r"\&").replace("%", r"\%").replace("_", r"\_").replace("#", r"\#")


def to_latex(table: Table, source_note: str = "") -> str:
    seqs = table.sequences
    ncol = 2 + 3 * len(seqs) + len(seqs)
    lines = [r"\begin{table*}[t]", r"\centering",
             rf"\caption{{{_tex_escape(table.title)}. {_tex_escape(source_note)}}}",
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
            cells = [_tex_escape(r.label), r"$\surd$" if r.mh else ""]
            for s in seqs:
                vals = r.values.get(s) or [None] * 3
                ranks = r.rank.get(s) or [None] * 3
                cells += [_tex_cell(v, k) for v, k in zip(vals, ranks)]
            cells += [_tex_escape(_pct(r.ate_change_pct.get(s))) for s in seqs]
            lines.append(" & ".join(cells) + r" \\")
        lines.append(r"\hline")
    lines += [r"\end{tabular}", "}", rf"\label{{tab:{table.name}}}", r"\end{table*}"]
    return "\n".join(lines) + "\n"


def load_table_inputs(metrics_dir: Path, row_keys: Sequence[str]) -> dict[str, dict[str, dict[str, Any]]]:
    """Read ``metrics_dir/<row>.json`` (the evaluate stage's output) for every row."""
    import json

    out = {}
    for key in row_keys:
        path = metrics_dir / f"{key}.json"
        if not path.exists():
            raise FormatError(f"metrics of row '{key}' not found (run `dvc repro evaluate@{key}`)", path)
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except json.JSONDecodeError as e:
            raise FormatError(f"invalid JSON: {e.msg}", path, e.lineno) from None
        seqs = data.get("sequences")
        if not isinstance(seqs, dict):
            raise FormatError("expected a 'sequences' mapping of per-sequence metrics", path)
        out[key] = seqs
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
