"""The benchmark report: the paper's tables 1-4 next to what was measured here, and plots, as Markdown and HTML.

Reads BENCH_DIR/{coarse,fine,medpnet,flow}.json (plus any other *.json there) as `medpnet bench` writes them.
Every file and key is optional: what is missing reads "not measured", never a crash.
"""

from __future__ import annotations

import base64
import html
import json
import math
import re
import statistics
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

NOT_MEASURED = "not measured"

# The paper's published figures (paper/medpnet.tex), verbatim as text (ratios parse them).
PAPER_TABLE1_COLUMNS = ("mse_r", "mse_t", "rmse_r", "rmse_t", "mae_r", "mae_t")
PAPER_TABLE1 = {
    "PointNetLK": ("51.271578", "0.114432", "6.842565", "0.089526", "7.664845", "0.045454"),
    "GeoTransformer": ("24.352470", "0.001422", "5.898481", "0.002177", "2.974119", "0.084997"),
    "PRNet": ("82.665150", "0.014432", "12.54549", "0.114551", "4.859481", "0.072361"),
    "DeepGMR": ("29.159647", "0.008747", "3.861095", "0.084411", "3.784151", "0.048944"),
    "DCP": ("24.372444", "0.009330", "4.851226", "0.017721", "2.311324", "0.027983"),
    "Efficient DCP": ("4.822984", "0.000231", "2.196129", "0.015187", "1.350260", "0.008338"),
}
PAPER_TABLE2 = {  # RMSE clean (mm), time clean (s), RMSE noisy (mm), time noisy (s)
    "SAC-IA": ("0.128", "47.64", "0.206", "53.76"),
    "4PCS": ("0.168", "13.32", "0.273", "16.11"),
    "NDT": ("0.158", "4.33", "0.182", "5.64"),
    "ICP": ("0.153", "12.47", "0.197", "18.12"),
    "MDR": ("0.092", "25.92", "0.148", "29.41"),
}
PAPER_TABLE3_ROT = (10, 20, 30)  # degrees
PAPER_TABLE3_TRANS = (100, 500, 1000)  # mm
PAPER_TABLE3 = {  # RMSE (mm) at rotation 10/20/30 deg, then translation 100/500/1000 mm
    "SAC-IA": ("0.004", "0.008", "0.015", "0.003", "0.007", "0.015"),
    "4PCS": ("0.002", "0.007", "0.011", "0.010", "0.014", "0.022"),
    "NDT": ("0.007", "0.009", "0.012", "0.001", "0.003", "0.010"),
    "ICP": ("0.002", "0.004", "0.008", "0.003", "0.008", "0.017"),
    "MDR": ("0.001", "0.001", "0.003", "0.001", "0.002", "0.002"),
}
PAPER_TABLE4 = {  # clean, noisy; the values repeat table 1's RMSE(R), so read them as rotation RMSE (deg)
    "PointNetLK": ("6.84315", "15.9744"),
    "DCP": ("4.85126", "5.87391"),
    "NDT": ("4.27784", "9.76239"),
    "Efficient DCP": ("2.19618", "3.71646"),
    "ICP": ("2.07729", "6.73248"),
    "MDR": ("1.94877", "4.67442"),
    "MEDPNet": ("1.17245", "1.32954"),
}

# Our method names -> the paper row they reproduce (for the "vs paper" ratios).
PAPER_NAME = {
    "efficient_dcp": "Efficient DCP",
    "dcp_v2": "DCP",
    "efficient_dcp_settled": "Efficient DCP",
    "dcp_v2_settled": "DCP",
    "multiscale_icp": "ICP",
    "multiscale_ndt": "NDT",
    "channels_parallel": "MDR",
    "icp": "ICP",
    "ndt": "NDT",
    "mdr": "MDR",
    "medpnet": "MEDPNet",
}

BENCH_FILES = ("coarse", "fine", "medpnet", "flow")


@dataclass
class BenchFile:
    """One bench JSON file, or why it is missing."""

    name: str
    path: Path
    data: dict | None = None
    problem: str | None = None

    @property
    def rows(self) -> list[dict]:
        """The file's "rows"; or rows derived from a {condition: {method: {metrics}}} table such as "table4"."""
        data = self.data or {}
        rows = data.get("rows")
        if isinstance(rows, list):
            return [r for r in rows if isinstance(r, dict)]
        for key in TABLE_KEYS:
            if isinstance(data.get(key), dict):
                return rows_from_table(data[key])
        return []

    def started(self) -> str:
        """When the bench ran, as recorded; else when the file was written."""
        started = started_text(self.data)
        if started == "unknown" and self.path.is_file():
            mtime = datetime.fromtimestamp(self.path.stat().st_mtime, UTC).strftime("%Y-%m-%d %H:%M UTC")
            started = f"not recorded (file written {mtime})"
        return started

    def provenance(self) -> str:
        """'machine ..., started ...' as the file records them."""
        if self.data is None:
            return f"{self.path.name}: {self.problem}"
        return f"{self.path.name}, machine: {machine_text(self.data.get('machine'))}, started: {self.started()}"


def started_text(data: dict | None) -> str:
    """When the bench ran: "started", or the names other benches use for it."""
    for key in ("started", "created", "started_at", "date"):
        if (data or {}).get(key):
            return str(data[key])
    return "unknown"


# A bench may write a table as {condition: {method: {metric: value}}} instead of rows; metric names it may use.
TABLE_KEYS = ("table4", "table")
ROW_ALIASES = {
    "rot_rmse_deg": ("rot_rmse_deg", "rotation_rmse_deg"),
    "rmse_mm": ("rmse_mm", "gt_point_rmse_mm", "gt_rmse_mm"),
    "seconds": ("seconds", "seconds_mean", "seconds_median"),
    "recall": ("recall",),
}


def rows_from_table(table: dict) -> list[dict]:
    """Rows {method, condition, ...} out of {condition: {method: {metrics}}}, metric names normalised."""
    rows = []
    for condition, methods in table.items():
        if not isinstance(methods, dict):
            continue
        for method, metrics in methods.items():
            if not isinstance(metrics, dict):
                continue
            row = {"method": str(method), "condition": str(condition), **metrics}
            for name, aliases in ROW_ALIASES.items():
                row[name] = next((metrics[a] for a in aliases if a in metrics), None)
            rows.append(row)
    return rows


def machine_text(machine) -> str:
    """A one-line description of the bench's "machine" record (a dict or a string)."""
    if not machine:
        return "unknown"
    if isinstance(machine, dict):
        keys = (
            "cpu",
            "processor",
            "cpu_model",
            "cores",
            "cpus",
            "cpu_count",
            "logical_cpus",
            "memory_gb",
            "ram_gb",
            "gpu",
        )
        parts = [f"{k} {machine[k]}" for k in keys if machine.get(k) not in (None, "")]
        parts += [f"{k} {v}" for k, v in machine.items() if k not in keys and isinstance(v, str | int | float)][:4]
        return ", ".join(parts)[:200] or "unknown"
    return str(machine)[:200]


def load_bench_dir(bench_dir: Path) -> dict[str, BenchFile]:
    """Every bench JSON in the folder (the four known names always present, maybe with a problem)."""
    bench_dir = Path(bench_dir)
    names = list(BENCH_FILES) + sorted(p.stem for p in bench_dir.glob("*.json") if p.stem not in BENCH_FILES)
    files = {}
    for name in names:
        path = bench_dir / f"{name}.json"
        bf = BenchFile(name, path)
        if not path.is_file():
            bf.problem = "no such file"
        else:
            try:
                data = json.loads(path.read_text())
            except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
                bf.problem = f"unreadable ({e})"
            else:
                if isinstance(data, dict):
                    bf.data = data
                else:
                    bf.problem = f"expected a JSON object, got {type(data).__name__}"
        files[name] = bf
    return files


# ---------- numbers ----------


def _num(v) -> float | None:
    if isinstance(v, bool) or not isinstance(v, int | float):
        return None
    return float(v) if math.isfinite(v) else None


def fmt(v, digits: int = 4) -> str:
    """A number with `digits` significant digits; None reads 'not measured'."""
    if v is None:
        return NOT_MEASURED
    if isinstance(v, str):
        return v
    if isinstance(v, bool):
        return str(v)
    if isinstance(v, list) and len(v) <= 12 and all(isinstance(x, int | float) for x in v):
        return "[" + ", ".join(fmt(x, digits) for x in v) + "]"
    if not isinstance(v, int | float):
        return json.dumps(v, default=str)[:80]  # a nested record: shown, not interpreted
    if not math.isfinite(v):
        return str(v)
    if 1e4 <= abs(v) < 1e9:
        return f"{v:,.0f}"  # counts and large sizes read better whole: 200,000 points
    if v != 0 and (abs(v) < 1e-3 or abs(v) >= 1e9):
        return f"{v:.{digits - 1}e}"
    return f"{v:.{digits}g}"


def ratio_text(measured: float | None, paper: float | str | None) -> str:
    """measured / paper as '0.5x'; empty when either side is missing."""
    paper = None if paper is None else float(paper)
    if measured is None or not paper:
        return ""
    return f"{measured / paper:.3g}x"


def aggregate(rows: Iterable[dict], key: str, how: str = "mean") -> float | None:
    """Mean (errors) or median (times) of a key over rows that have it as a finite number."""
    vals = [v for v in (_num(r.get(key)) for r in rows) if v is not None]
    if not vals:
        return None
    return statistics.median(vals) if how == "median" else statistics.fmean(vals)


def _hashable(v):
    return v if v is None or isinstance(v, str | int | float) else json.dumps(v, default=str)


def group(rows: Iterable[dict], *keys: str) -> dict[tuple, list[dict]]:
    out: dict[tuple, list[dict]] = {}
    for r in rows:
        key = tuple(_hashable(r.get(k)) for k in keys)
        out.setdefault(key, []).append(r)
    return out


def methods_in_order(rows: Iterable[dict]) -> list[str]:
    seen: dict[str, None] = {}
    for r in rows:
        if isinstance(r.get("method"), str):
            seen.setdefault(r["method"], None)
    return list(seen)


# ---------- the document: one block list rendered as Markdown and HTML ----------


@dataclass
class Doc:
    blocks: list[tuple] = field(default_factory=list)

    def h(self, level: int, text: str) -> None:
        self.blocks.append(("h", level, text))

    def p(self, text: str) -> None:
        self.blocks.append(("p", text))

    def table(self, headers: list[str], rows: list[list[str]]) -> None:
        self.blocks.append(("table", headers, rows))

    def img(self, rel: str, alt: str) -> None:
        self.blocks.append(("img", rel, alt))

    def markdown(self) -> str:
        out = []
        for b in self.blocks:
            if b[0] == "h":
                out.append("#" * b[1] + " " + b[2])
            elif b[0] == "p":
                out.append(b[1])
            elif b[0] == "table":
                cell = lambda s: str(s).replace("|", "\\|")  # noqa: E731
                out.append("| " + " | ".join(cell(h) for h in b[1]) + " |")
                out.append("|" + "|".join(" --- " for _ in b[1]) + "|")
                out.extend("| " + " | ".join(cell(c) for c in row) + " |" for row in b[2])
            elif b[0] == "img":
                out.append(f"![{b[2]}]({b[1]})")
            out.append("")
        return "\n".join(out)

    def html(self, title: str, base: Path | None = None) -> str:
        """A self-contained page: with `base`, images are embedded as data URIs (one file to mail around)."""

        def inline(s: str) -> str:
            s = html.escape(s)
            s = re.sub(r"\*\*(.+?)\*\*", r"<b>\1</b>", s)
            return re.sub(r"`(.+?)`", r"<code>\1</code>", s)

        out = [
            "<!doctype html>",
            '<html><head><meta charset="utf-8">',
            f"<title>{html.escape(title)}</title>",
            "<style>body{font-family:sans-serif;max-width:1200px;margin:2em auto;padding:0 1em}"
            "table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #bbb;padding:3px 8px;text-align:right}"
            "td:first-child,th:first-child,td:nth-child(2){text-align:left}th{background:#eee}"
            "tr.paper td{color:#555;background:#f7f7f7}img{max-width:100%}</style>",
            "</head><body>",
        ]
        for b in self.blocks:
            if b[0] == "h":
                out.append(f"<h{b[1]}>{inline(b[2])}</h{b[1]}>")
            elif b[0] == "p":
                out.append(f"<p>{inline(b[1])}</p>")
            elif b[0] == "table":
                out.append("<table><tr>" + "".join(f"<th>{inline(h)}</th>" for h in b[1]) + "</tr>")
                for row in b[2]:
                    cls = ' class="paper"' if len(row) > 1 and str(row[1]).startswith("paper") else ""
                    out.append(f"<tr{cls}>" + "".join(f"<td>{inline(str(c))}</td>" for c in row) + "</tr>")
                out.append("</table>")
            elif b[0] == "img":
                src = html.escape(b[1])
                if base is not None and (base / b[1]).is_file():
                    src = "data:image/png;base64," + base64.b64encode((base / b[1]).read_bytes()).decode()
                out.append(f'<p><img src="{src}" alt="{html.escape(b[2])}"></p>')
        out.append("</body></html>")
        return "\n".join(out)


# ---------- tables ----------


def table1(doc: Doc, coarse: BenchFile, more: BenchFile | None = None) -> None:
    """Table 1 from coarse.json, then the same networks on more pairs from table1.json (`bench table1`)."""
    doc.h(2, "Table 1: coarse registration (Efficient DCP and peers)")
    headers = [
        "Model",
        "source",
        "MSE(R)",
        "MSE(t)",
        "RMSE(R)",
        "RMSE(t)",
        "MAE(R)",
        "MAE(t)",
        "seconds",
        "RMSE(R) vs paper",
    ]
    rows = [[name, "paper", *(fmt(v, 7) for v in vals), "", ""] for name, vals in PAPER_TABLE1.items()]
    sources = [(coarse, "")] + ([(more, f" ({more.name}.json)")] if more is not None and more.rows else [])
    for bench, where in sources:
        for (method, condition), rs in group(bench.rows, "method", "condition").items():
            # Only the paper's own protocol compares with its figures (not, e.g., uniform SO(3) rotations).
            same_protocol = "table1" in str(condition) or len({_hashable(r.get("condition")) for r in bench.rows}) == 1
            paper = PAPER_TABLE1.get(PAPER_NAME.get(method, "")) if same_protocol else None
            rmse_r = aggregate(rs, "rmse_r")
            pairs = rs[0].get("pairs") if len(rs) == 1 else None
            rows.append(
                [
                    str(method),
                    f"here: {condition}"
                    + (f", {pairs} pairs" if where and pairs else "")
                    + where
                    + (f" (n={len(rs)})" if len(rs) > 1 else ""),
                    *(fmt(aggregate(rs, k)) for k in PAPER_TABLE1_COLUMNS),
                    fmt(aggregate(rs, "seconds", "median")),
                    ratio_text(rmse_r, paper[2] if paper else None),
                ]
            )
    if not coarse.rows:
        rows.append(["efficient_dcp", "here", *[NOT_MEASURED] * 7, ""])
    doc.table(headers, rows)
    doc.p(
        "R in degrees (Euler angles, as DCP computes them); t measured here in mm. The paper does not give the unit "
        "of t, and its values (0.0002-0.1) suggest clouds scaled to the unit sphere: compare the rotation columns. "
        f"Measured: {coarse.provenance()}" + (f"; {more.provenance()}" if more is not None and more.rows else "") + "."
    )


def _condition_columns(rows: list[dict], prefix: str) -> list[str]:
    return sorted(
        {r["condition"] for r in rows if isinstance(r.get("condition"), str) and r["condition"].startswith(prefix)},
        key=_condition_key,
    )


def _condition_key(c: str):
    c = re.sub(r"^table\d_", "", c)  # the table's own number is not a parameter
    m = re.search(r"(\d+(?:\.\d+)?)", c)
    kind = 0 if "clean" in c and "noisy" not in c else 1
    return (re.sub(r"[\d.]+", "", c), kind, float(m.group(1)) if m else 0.0, c)


def table2(doc: Doc, fine: BenchFile) -> None:
    doc.h(2, "Table 2: fine registration on clean and noisy scans")
    conds = _condition_columns(fine.rows, "table2_")
    clean = [c for c in conds if "noisy" not in c] or ["table2_clean"]
    noisy = [c for c in conds if "noisy" in c] or ["table2_noisy_0.1mm"]
    # Paper columns: clean then its noisy (0.1); ours: every clean and noisy condition measured.
    headers = ["Method", "source"]
    for c in clean + noisy:
        label = c.removeprefix("table2_")
        headers += [f"RMSE {label} (mm)", f"time {label} (s)"]
    headers += ["RMSE clean vs paper", "time clean vs paper"]
    rows = []
    for name, (rc, tc, rn, tn) in PAPER_TABLE2.items():
        paper_cells = (
            [fmt(rc), fmt(tc)] + ["", ""] * (len(clean) - 1) + [fmt(rn), fmt(tn)] + ["", ""] * (len(noisy) - 1)
        )
        rows.append([name, "paper (noisy: 0.1)", *paper_cells, "", ""])
    by = group(fine.rows, "method", "condition")
    for method in methods_in_order(r for r in fine.rows if str(r.get("condition", "")).startswith("table2_")):
        cells = []
        for c in clean + noisy:
            rs = by.get((method, c), [])
            cells += [fmt(aggregate(rs, "rmse_mm")), fmt(aggregate(rs, "seconds", "median"))]
        paper = PAPER_TABLE2.get(PAPER_NAME.get(method, ""))
        rs = by.get((method, clean[0]), [])
        cells += [
            ratio_text(aggregate(rs, "rmse_mm"), paper[0] if paper else None),
            ratio_text(aggregate(rs, "seconds", "median"), paper[1] if paper else None),
        ]
        rows.append([method, "here", *cells])
    if len(rows) == len(PAPER_TABLE2):
        rows.append(["multiscale_icp", "here", *[NOT_MEASURED] * (2 * len(clean + noisy)), "", ""])
    doc.table(headers, rows)
    doc.p(
        "RMSE: ground-truth point RMSE (mm) here; the paper's RMSE on its DieCastCloud scans (real parts, "
        "a UR16e with a CIRRUS 3D 300 scanner), noise 'intensity 0.1'. Times are per pair. "
        f"Measured: {fine.provenance()}."
    )


def table3(doc: Doc, fine: BenchFile) -> None:
    doc.h(2, "Table 3: initial rotation and translation")
    rot_conds = [c for c in _condition_columns(fine.rows, "table3_rot")]
    trans_conds = [c for c in _condition_columns(fine.rows, "table3_trans")]
    if not rot_conds:
        rot_conds = [f"table3_rot{a}_clean" for a in PAPER_TABLE3_ROT]
    if not trans_conds:
        trans_conds = [f"table3_trans{t}_clean" for t in PAPER_TABLE3_TRANS]
    conds = rot_conds + trans_conds
    headers = ["Method", "source", *(c.removeprefix("table3_") + " (mm)" for c in conds), "mean vs paper"]
    rows = []
    paper_cols = [f"table3_rot{a}_clean" for a in PAPER_TABLE3_ROT] + [
        f"table3_trans{t}_clean" for t in PAPER_TABLE3_TRANS
    ]
    for name, vals in PAPER_TABLE3.items():
        lookup = dict(zip(paper_cols, vals, strict=True))
        rows.append([name, "paper", *(fmt(lookup.get(c)) if c in lookup else "" for c in conds), ""])
    by = group(fine.rows, "method", "condition")
    measured = methods_in_order(r for r in fine.rows if str(r.get("condition", "")).startswith("table3_"))
    for method in measured:
        vals = [aggregate(by.get((method, c), []), "rmse_mm") for c in conds]
        paper = PAPER_TABLE3.get(PAPER_NAME.get(method, ""))
        shared = [
            (v, dict(zip(paper_cols, paper, strict=True))[c])
            for v, c in zip(vals, conds, strict=True)
            if paper and v is not None and c in paper_cols
        ]
        ratio = ""
        if shared:
            ratio = ratio_text(statistics.fmean(v for v, _ in shared), statistics.fmean(float(p) for _, p in shared))
        rows.append([method, "here", *(fmt(v) for v in vals), ratio])
    if not measured:
        rows.append(["multiscale_icp", "here", *[NOT_MEASURED] * len(conds), ""])
    doc.table(headers, rows)
    doc.p(
        "Ground-truth point RMSE (mm) after fine registration from a rotation about a random axis or a translation "
        "in a random direction (the paper's text says 10/30/90 deg, its table 10/20/30). "
        f"Measured: {fine.provenance()}."
    )


def table4(doc: Doc, med: BenchFile) -> None:
    doc.h(2, "Table 4: every stage and the whole MEDPNet")
    measured = {r["condition"] for r in med.rows if isinstance(r.get("condition"), str)}
    # The paper's two columns are always shown; other measured conditions follow.
    measured |= {"clean"} | (set() if any(c.startswith("noisy") for c in measured) else {"noisy"})
    conds = sorted(measured, key=lambda c: (c != "clean", not c.startswith("noisy"), c))
    headers = ["Method", "source"]
    for c in conds:
        headers += [f"rot RMSE {c} (deg)", f"point RMSE {c} (mm)", f"recall {c}", f"time {c} (s)"]
    headers.append("rot RMSE clean vs paper")
    rows = []
    for name, (clean, noisy) in PAPER_TABLE4.items():
        cells = []
        for c in conds:
            v = clean if c == "clean" else noisy if c.startswith("noisy") else None
            cells += [fmt(v) if v is not None else "", "", "", ""]
        rows.append([name, "paper", *cells, ""])
    by = group(med.rows, "method", "condition")
    for method in methods_in_order(med.rows):
        cells = []
        for c in conds:
            rs = by.get((method, c), [])
            cells += [
                fmt(aggregate(rs, "rot_rmse_deg")),
                fmt(aggregate(rs, "rmse_mm")),
                fmt(aggregate(rs, "recall"), 3),
                fmt(aggregate(rs, "seconds", "median")),
            ]
        paper = PAPER_TABLE4.get(PAPER_NAME.get(method, ""))
        cells.append(ratio_text(aggregate(by.get((method, "clean"), []), "rot_rmse_deg"), paper[0] if paper else None))
        rows.append([method, "here", *cells])
    if not med.rows:
        rows.append(["medpnet", "here", *[NOT_MEASURED] * (4 * len(conds)), ""])
    doc.table(headers, rows)
    doc.p(
        "The paper's table 4 gives one number per method; its values repeat table 1's RMSE(R), so they are compared "
        f"with the rotation RMSE (deg) here. Measured: {med.provenance()}."
    )


SKIP_KEYS = {"rows", "machine", "started", "created", "per_pair", *TABLE_KEYS}


def flatten(d: dict, prefix: str = "", depth: int = 3) -> list[tuple[str, object]]:
    """Scalar leaves of nested dicts as ("a.b.c", value); short scalar lists as JSON; record lists skipped."""
    out: list[tuple[str, object]] = []
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict) and depth > 1:
            out += flatten(v, key + ".", depth - 1)
        elif isinstance(v, list):
            if len(v) <= 12 and all(isinstance(v_, int | float) for v_ in v):
                out.append((key, v))
            elif len(v) <= 8 and all(v_ is None or isinstance(v_, str | int | float) for v_ in v):
                out.append((key, json.dumps(v)))
        elif not isinstance(v, dict):
            out.append((key, v))
    return out


def generic_sections(doc: Doc, bf: BenchFile) -> None:
    """Everything else the file records: ratios and targets first, then other values and record lists."""
    if bf.data is None:
        return
    order = {"ratios": 0, "targets": 1}
    keys = sorted((k for k in bf.data if k not in SKIP_KEYS), key=lambda k: order.get(k, 2))
    scalars = [(k, v) for k, v in bf.data.items() if k not in SKIP_KEYS and not isinstance(v, dict | list)]
    if scalars:
        doc.h(3, f"{bf.name}: run")
        doc.table(["key", "value"], [[str(k), fmt(v)] for k, v in scalars])
    for key in keys:
        value = bf.data[key]
        if isinstance(value, dict):
            leaves = flatten(value)
            if leaves:
                doc.h(3, f"{bf.name}: {key}")
                doc.table(["key", "value"], [[k, fmt(v)] for k, v in leaves[:60]])
                if len(leaves) > 60:
                    doc.p(f"({len(leaves) - 60} more in {bf.path.name})")
        elif isinstance(value, list) and value and all(isinstance(v, dict) for v in value):
            cols = list(dict.fromkeys(k for v in value for k in v if not isinstance(v[k], dict | list)))[:12]
            doc.h(3, f"{bf.name}: {key}")
            shown = value[:40]
            doc.table(cols, [[fmt(v.get(c)) if v.get(c) is not None else "" for c in cols] for v in shown])
            if len(value) > len(shown):
                doc.p(f"({len(value) - len(shown)} more rows in {bf.path.name})")


# ---------- plots ----------


def _footer(fig, what: str, bf: BenchFile) -> None:
    fig.text(0.01, 0.005, f"{what}. {bf.provenance()}", fontsize=7, color="#444", ha="left", va="bottom", wrap=True)


def _series(rows: list[dict], cond_re: str, y: str) -> dict[str, list[tuple[float, float]]]:
    """method -> sorted [(x parsed from the condition, mean y)]."""
    out: dict[str, list[tuple[float, float]]] = {}
    for (method, cond), rs in group(rows, "method", "condition").items():
        m = re.search(cond_re, str(cond))
        v = aggregate(rs, y)
        if m and v is not None:
            out.setdefault(str(method), []).append((float(m.group(1)) if m.groups() and m.group(1) else 0.0, v))
    return {k: sorted(v) for k, v in out.items()}


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _legend(ax, **kwargs) -> None:
    if ax.get_legend_handles_labels()[0]:
        ax.legend(**kwargs)


def _positive(points):
    return [(x, y) for x, y in points if y > 0]


def plot_initial_pose(fine: BenchFile, path: Path) -> bool:
    rot = _series(fine.rows, r"rot(\d+(?:\.\d+)?)", "rmse_mm")
    trans = _series(fine.rows, r"trans(\d+(?:\.\d+)?)", "rmse_mm")
    if not rot and not trans:
        return False
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.4), layout="constrained")
    for ax, series, xs_paper, offset, xlabel in (
        (axes[0], rot, PAPER_TABLE3_ROT, 0, "initial rotation (deg, random axis)"),
        (axes[1], trans, PAPER_TABLE3_TRANS, 3, "initial translation (mm, random direction)"),
    ):
        for method, pts in series.items():
            pts = _positive(pts)
            if pts:
                ax.plot(*zip(*pts, strict=True), marker="o", label=method)
        for name in ("ICP", "NDT", "MDR"):
            vals = [float(v) for v in PAPER_TABLE3[name][offset : offset + 3]]
            ax.plot(xs_paper, vals, ls="--", color="grey", alpha=0.6, marker="x", lw=1)
            ax.annotate(f"paper {name}", (xs_paper[-1], vals[-1]), fontsize=7, color="grey")
        ax.set_yscale("log")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("ground-truth point RMSE (mm)")
        ax.grid(True, which="both", alpha=0.3)
    _legend(axes[0], fontsize=7)
    fig.suptitle("Error vs initial pose (table 3 protocol)")
    fig.get_layout_engine().set(rect=(0, 0.075, 1, 0.925))
    _footer(fig, "Measured: fine registration from clean pairs offset by a fixed rotation or translation", fine)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def plot_noise(fine: BenchFile, path: Path) -> bool:
    rows = [r for r in fine.rows if str(r.get("condition", "")).startswith("table2_")] or fine.rows
    noisy = _series(rows, r"noisy_(\d+(?:\.\d+)?)\s*mm", "rmse_mm")
    clean = _series([r for r in rows if re.fullmatch(r"table2_clean", str(r.get("condition")))], r"()clean", "rmse_mm")
    outl = {m: v for m, v in _series(rows, r"noisy_(\d+(?:\.\d+)?)\s*mm.*outlier", "rmse_mm").items()}
    if not noisy:
        return False
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7.5, 4.6), layout="constrained")
    for method in methods_in_order(rows):
        pts = clean.get(method, []) + [p for p in noisy.get(method, []) if p not in outl.get(method, [])]
        pts = _positive(sorted(pts))
        if pts:
            line = ax.plot(*zip(*pts, strict=True), marker="o", label=method)[0]
            o = _positive(outl.get(method, []))
            if o:
                ax.plot(*zip(*o, strict=True), ls="", marker="^", color=line.get_color())
    ax.plot(
        [0, 0.1],
        [float(PAPER_TABLE2["MDR"][0]), float(PAPER_TABLE2["MDR"][2])],
        ls="--",
        color="grey",
        marker="x",
        label="paper MDR",
    )
    ax.set_yscale("log")
    ax.set_xlabel("noise sigma (mm); triangles: with stray returns")
    ax.set_ylabel("ground-truth point RMSE (mm)")
    ax.grid(True, which="both", alpha=0.3)
    _legend(ax, fontsize=7, ncols=2)
    ax.set_title("Error vs noise (table 2 protocol)")
    fig.get_layout_engine().set(rect=(0, 0.085, 1, 0.915))
    _footer(fig, "Measured: fine registration of clean and noisy pairs", fine)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def plot_scale(fine: BenchFile, path: Path) -> bool:
    rows = [r for r in fine.rows if str(r.get("condition", "")).startswith("scale_")]
    if not rows:
        return False
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.4), layout="constrained")
    drew = False
    for ax, key, label in ((axes[0], "seconds", "time per pair (s)"), (axes[1], "peak_mb", "peak memory (MB)")):
        for method, rs in group(rows, "method").items():
            pts = []
            for (n,), rn in group(rs, "n_points").items():
                v = aggregate(rn, key, "median")
                if _num(n) and v is not None and v > 0:
                    pts.append((float(n), v))
            if pts:
                ax.plot(*zip(*sorted(pts), strict=True), marker="o", label=str(method[0]))
                drew = True
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("points per cloud")
        ax.set_ylabel(label)
        ax.grid(True, which="both", alpha=0.3)
    if not drew:
        plt.close(fig)
        return False
    _legend(axes[0], fontsize=7)
    fig.suptitle("Time and memory vs number of points")
    fig.get_layout_engine().set(rect=(0, 0.075, 1, 0.925))
    _footer(fig, "Measured: one pair per size, peak memory as the fine bench records it", fine)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


ABLATION_KEYS = ("ablation", "fusion_ablation", "pairs")
CHANNELS = {"icp": ("icp",), "ndt": ("ndt",), "fused": ("fused", "medpnet", "mdr")}
METRIC_LABEL = {
    "rmse_mm": "ground-truth point RMSE (mm)",
    "gt_rmse_mm": "ground-truth point RMSE (mm)",
    "mm": "ground-truth point RMSE (mm)",
    "rot_err_deg": "rotation error (deg)",
    "rot_error_deg": "rotation error (deg)",
}
METRICS = ("rmse_mm", "gt_rmse_mm", "mm", "rot_err_deg", "rot_error_deg", "err", "error")


def ablation_entries(med: BenchFile) -> list[dict]:
    """Per-pair records: a list, or {"pairs": list | {condition: list}} (the condition is kept on each)."""
    for key in ABLATION_KEYS:
        v = (med.data or {}).get(key)
        if isinstance(v, dict):
            v = next((v[k] for k in ABLATION_KEYS if k in v), None)
        if isinstance(v, dict):
            return [
                {"condition": str(cond), **e}
                for cond, entries in v.items()
                if isinstance(entries, list)
                for e in entries
                if isinstance(e, dict)
            ]
        if isinstance(v, list):
            return [e for e in v if isinstance(e, dict)]
    return []


def channel_value(entry: dict, channel: str, metric: str) -> float | None:
    """The entry's error for a channel: `{channel}_{metric}`, or entry[channel][metric], or entry[channel] itself."""
    for name in CHANNELS[channel]:
        if (v := _num(entry.get(f"{name}_{metric}"))) is not None:
            return v
        sub = entry.get(name)
        if isinstance(sub, dict) and (v := _num(sub.get(metric))) is not None:
            return v
    return None


def ablation_metric(entries: list[dict]) -> str | None:
    """The first metric every channel reports in the entries (so all points share one axis)."""
    for metric in METRICS:
        if entries and all(channel_value(entries[0], c, metric) is not None for c in CHANNELS):
            return metric
    if entries and all(_num(entries[0].get(c)) is not None for c in CHANNELS):
        return ""  # plain numbers: entry["icp"] = 0.01
    return None


def _channel(entry: dict, channel: str, metric: str) -> float | None:
    return channel_value(entry, channel, metric) if metric else _num(entry.get(channel))


def plot_ablation(med: BenchFile, path: Path) -> bool:
    entries = ablation_entries(med)
    metric = ablation_metric(entries)
    if metric is None:
        return False
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.4), layout="constrained")
    xs = list(range(len(entries)))
    for channel, marker in (("icp", "s"), ("ndt", "^"), ("fused", "o")):
        ys = [_channel(e, channel, metric) for e in entries]
        pts = [(x, y) for x, y in zip(xs, ys, strict=True) if y is not None and y > 0]
        if pts:
            axes[0].plot(*zip(*pts, strict=True), ls="", marker=marker, label=channel, alpha=0.8)
    label = METRIC_LABEL.get(metric, metric or "error")
    axes[0].set_yscale("log")
    axes[0].set_xlabel("pair" + (" (conditions in file order)" if any("condition" in e for e in entries) else ""))
    axes[0].set_ylabel(label)
    _legend(axes[0], fontsize=8)
    axes[0].set_title("each channel and the fused result, per pair")
    points: dict[str, list[tuple[float, float]]] = {}
    no_worse = []
    for e in entries:
        i, n, f = (_channel(e, c, metric) for c in ("icp", "ndt", "fused"))
        if i is not None and n is not None and f is not None and min(i, n) > 0 and f > 0:
            points.setdefault(str(e.get("condition", "pairs")), []).append((min(i, n), f))
            # The bench's own verdict (it may allow a tolerance), else strictly no worse.
            flag = e.get("fused_ge_better")
            no_worse.append(bool(flag) if isinstance(flag, bool) else f <= min(i, n) * (1 + 1e-9))
    if points:
        for cond, pts in points.items():
            axes[1].loglog(*zip(*pts, strict=True), "o", alpha=0.7, label=cond)
        flat = [v for pts in points.values() for p in pts for v in p]
        lo, hi = min(flat), max(flat)
        axes[1].plot([lo, hi], [lo, hi], "k--", lw=1, label="fused = better channel")
        share = sum(no_worse) / len(no_worse)
        axes[1].set_title(
            f"fused no worse than the better channel\non {share:.0%} of {len(no_worse)} pairs", fontsize=11
        )
        _legend(axes[1], fontsize=8)
    axes[1].set_xlabel(f"better channel: {label}")
    axes[1].set_ylabel(f"fused: {label}")
    for ax in axes:
        ax.grid(True, which="both", alpha=0.3)
    fig.get_layout_engine().set(rect=(0, 0.075, 1, 0.925))
    _footer(fig, "Measured: the fusion ablation of the MEDPNet bench (below the dashed line: fusion helped)", med)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def plot_attention(coarse: BenchFile, path: Path) -> bool:
    """Attention (and whole-network) cost vs points from coarse.json's "attention" records, log-log."""
    entries = [e for e in (coarse.data or {}).get("attention") or [] if isinstance(e, dict)]
    if not entries:
        return False
    name_key = next((k for k in ("attention", "variant", "method", "name", "kind") if k in entries[0]), None)
    # Series: the variant, what was timed (attention alone or the network) and the width when it varies.
    extra_keys = [k for k in ("what", "part", "scope", "module", "width") if len({str(e.get(k)) for e in entries}) > 1]
    n_key = next((k for k in ("n_points", "points", "n") if k in entries[0]), None)
    if name_key is None or n_key is None:
        return False
    y_keys = [k for k in ("seconds", "peak_mb", "peak_mib") if any(_num(e.get(k)) for e in entries)]
    if not y_keys:
        return False
    plt = _plt()
    fig, axes = plt.subplots(1, len(y_keys), figsize=(5.5 * len(y_keys), 4.4), layout="constrained", squeeze=False)
    for ax, key in zip(axes[0], y_keys, strict=True):
        for label, es in group(entries, name_key, *extra_keys).items():
            pts = sorted(
                (_num(e.get(n_key)), _num(e.get(key)))
                for e in es
                if (_num(e.get(n_key)) or 0) > 0 and (_num(e.get(key)) or 0) > 0  # log axes
            )
            if pts:
                names = [str(label[0])] + [
                    f"{k} {v}" if k == "width" else str(v) for k, v in zip(extra_keys, label[1:], strict=True)
                ]
                ax.plot(*zip(*pts, strict=True), marker="o", label=", ".join(names))
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("points per cloud")
        ax.set_ylabel({"seconds": "time (s)", "peak_mb": "peak memory (MB)", "peak_mib": "peak memory (MiB)"}[key])
        ax.grid(True, which="both", alpha=0.3)
        _legend(ax, fontsize=7)
    fig.suptitle("Efficient vs dot-product attention: cost vs number of points")
    fig.get_layout_engine().set(rect=(0, 0.075, 1, 0.925))
    _footer(fig, "Measured: the coarse bench's attention records", coarse)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


PLOTS: tuple[tuple[str, str, str, Callable[[BenchFile, Path], bool]], ...] = (
    ("error_vs_initial_pose.png", "fine", "Error vs initial rotation and translation", plot_initial_pose),
    ("error_vs_noise.png", "fine", "Error vs noise", plot_noise),
    ("scale.png", "fine", "Time and memory vs number of points (log-log)", plot_scale),
    ("fused_vs_channels.png", "medpnet", "Fused vs channel errors per pair", plot_ablation),
    ("attention_cost.png", "coarse", "Attention cost vs number of points (log-log)", plot_attention),
)


def build_report(
    bench_dir: str | Path, out_dir: str | Path, progress: Callable[[int], None] | None = None
) -> dict[str, Path]:
    """Write out_dir/report.md, report.html and figures/*.png; returns their paths by name."""
    from storage.clouds import atomic_path

    bench_dir, out_dir = Path(bench_dir), Path(out_dir)
    if not bench_dir.is_dir():
        raise FileNotFoundError(f"{bench_dir}: no such benchmark folder")
    figures = out_dir / "figures"
    figures.mkdir(parents=True, exist_ok=True)
    advance = progress or (lambda n=1: None)
    files = load_bench_dir(bench_dir)
    now = datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC")

    doc = Doc()
    doc.h(1, "medpnet benchmark report")
    doc.p(
        f"Built {now} from `{bench_dir}`. Paper rows are the published figures of Du et al. (MEDPNet), verbatim; "
        "rows marked 'here' were measured by `medpnet bench` on the machine named under each table. "
        "'vs paper' is measured / published for the paper's row that the method reproduces: below 1x is a "
        "smaller error (or a shorter time) than published."
    )
    doc.table(
        ["file", "machine", "started", "status"],
        [
            [
                f"{bf.name}.json",
                machine_text(bf.data.get("machine")) if bf.data else "",
                bf.started() if bf.data else "",
                (f"{len(bf.rows)} rows" if bf.rows else "read (no rows)")
                if bf.data
                else f"{NOT_MEASURED}: {bf.problem}",
            ]
            for bf in files.values()
        ],
    )
    table1(doc, files["coarse"], files.get("table1"))
    table2(doc, files["fine"])
    table3(doc, files["fine"])
    table4(doc, files["medpnet"])
    advance(1)

    doc.h(2, "Plots")
    written: dict[str, Path] = {}
    for name, source, caption, plot in PLOTS:
        path = figures / name
        with atomic_path(path) as tmp:
            ok = plot(files[source], tmp)
            if not ok:
                tmp.write_bytes(b"")
        if ok:
            doc.h(3, caption)
            doc.img(f"figures/{name}", caption)
            written[name] = path
        else:
            path.unlink(missing_ok=True)
            doc.h(3, caption)
            doc.p(f"{NOT_MEASURED}: `{source}.json` has no rows for this plot ({files[source].provenance()}).")
        advance(1)

    doc.h(2, "Everything else the benchmarks recorded")
    for bf in files.values():
        generic_sections(doc, bf)
        if (
            bf.name not in ("coarse", "table1", "fine", "medpnet")
            and isinstance((bf.data or {}).get("rows"), list)
            and bf.rows
        ):
            cols = list(dict.fromkeys(k for r in bf.rows for k in r if not isinstance(r[k], dict | list)))[:12]
            doc.h(3, f"{bf.name}: rows")
            doc.table(cols, [[fmt(r.get(c)) if r.get(c) is not None else "" for c in cols] for r in bf.rows[:60]])
    advance(1)

    md, page = out_dir / "report.md", out_dir / "report.html"
    with atomic_path(md) as tmp:
        tmp.write_text(doc.markdown())
    with atomic_path(page) as tmp:
        tmp.write_text(doc.html("medpnet benchmark report", base=out_dir))
    paths = {"report.md": md, "report.html": page, **written}
    for path in paths.values():
        path.chmod(0o644)  # atomic_path's temp files are private (mkstemp); a report is for everyone to read
    return paths


STEPS = 2 + len(PLOTS)  # for a progress bar over build_report
