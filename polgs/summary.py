"""run/eval/summary.html: one page per evaluated run — metrics, the loss curve, the config, the timing.

Read from the run folder (polgs.outputs lists it): the loss curve from log.jsonl (the `loss` column and
every `l_*` term), the config from config.json, the timing from fit_summary.json (and log.jsonl's last
it/s); the metrics are those of metrics.json. A file the run lacks is named on the page, not guessed.
Every text that comes from files (view names, config values) is HTML-escaped.
"""

from __future__ import annotations

import html
import json
import math
from pathlib import Path

from .atomic import write_atomic

_COLOURS = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2", "#17becf")


def _e(x) -> str:
    return html.escape(str(x), quote=True)


def read_log(path: Path) -> tuple[list[dict], int]:
    """(records of log.jsonl, number of lines that are not a JSON object) — a killed run may leave a
    partial last line."""
    recs, bad = [], 0
    for line in path.read_text().splitlines():
        if not line.strip():
            continue
        try:
            r = json.loads(line)
        except json.JSONDecodeError:
            bad += 1
            continue
        if isinstance(r, dict) and isinstance(r.get("iteration"), (int, float)):
            recs.append(r)
        else:
            bad += 1
    return recs, bad


def loss_series(records: list[dict]) -> dict[str, list[tuple[float, float]]]:
    """{name: [(iteration, value)]} for `loss` and every `l_*` column (finite positive values: the curve is
    drawn on a log axis; a term that is still 0 — before the warm-up — has no point there)."""
    names: list[str] = []
    for r in records:
        for k, v in r.items():
            if (k == "loss" or k.startswith("l_")) and k not in names and isinstance(v, (int, float)):
                names.append(k)
    out = {}
    for k in names:
        pts = [(float(r["iteration"]), float(r[k])) for r in records
               if isinstance(r.get(k), (int, float)) and math.isfinite(r[k]) and r[k] > 0]
        if pts:
            out[k] = pts
    return out


def loss_curve_svg(series: dict[str, list[tuple[float, float]]], width: int = 640, height: int = 260) -> str:
    """An inline SVG: one polyline per series, iteration on x, log10(value) on y, decade grid, legend."""
    if not series:
        return "<p>log.jsonl has no positive loss values to draw.</p>"
    xs = [x for pts in series.values() for x, _ in pts]
    ys = [math.log10(y) for pts in series.values() for _, y in pts]
    x0, x1 = min(xs), max(xs)
    y0, y1 = math.floor(min(ys)), math.ceil(max(ys))
    x1 = x1 if x1 > x0 else x0 + 1
    y1 = y1 if y1 > y0 else y0 + 1
    ml, mr, mt, mb = 56, 110, 10, 30
    pw, ph = width - ml - mr, height - mt - mb
    px = lambda x: ml + (x - x0) / (x1 - x0) * pw  # noqa: E731
    py = lambda ly: mt + (y1 - ly) / (y1 - y0) * ph  # noqa: E731
    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" class="loss-curve" width="{width}" height="{height}" '
             f'font-size="11" font-family="sans-serif">',
             f'<rect x="{ml}" y="{mt}" width="{pw}" height="{ph}" fill="none" stroke="#888"/>']
    for d in range(y0, y1 + 1):
        y = py(d)
        parts.append(f'<line x1="{ml}" y1="{y:.1f}" x2="{ml + pw}" y2="{y:.1f}" stroke="#ddd"/>'
                     f'<text x="{ml - 4}" y="{y + 4:.1f}" text-anchor="end">1e{d}</text>')
    parts.append(f'<text x="{ml}" y="{height - 8}">{x0:g}</text>'
                 f'<text x="{ml + pw}" y="{height - 8}" text-anchor="end">{x1:g}</text>'
                 f'<text x="{ml + pw / 2:.0f}" y="{height - 8}" text-anchor="middle">iteration</text>')
    for j, (name, pts) in enumerate(series.items()):
        c = _COLOURS[j % len(_COLOURS)]
        coords = " ".join(f"{px(x):.1f},{py(math.log10(y)):.1f}" for x, y in pts)
        parts.append(f'<polyline data-series="{_e(name)}" fill="none" stroke="{c}" stroke-width="1.3" '
                     f'points="{coords}"/>')
        ly = mt + 12 + 16 * j
        parts.append(f'<line x1="{ml + pw + 8}" y1="{ly - 4}" x2="{ml + pw + 24}" y2="{ly - 4}" stroke="{c}" '
                     f'stroke-width="2"/><text x="{ml + pw + 28}" y="{ly}">{_e(name)}</text>')
    parts.append("</svg>")
    return "".join(parts)


def flat_items(d: dict, prefix: str = "") -> list[tuple[str, object]]:
    """A nested JSON object's leaves as (dotted key, value)."""
    rows = []
    for k, v in d.items():
        if isinstance(v, dict):
            rows += flat_items(v, f"{prefix}{k}.")
        else:
            rows.append((f"{prefix}{k}", v))
    return rows


def _json_file(path: Path) -> tuple[dict | None, str | None]:
    """(content, None), or (None, why it is not shown)."""
    if not path.is_file():
        return None, f"the run has no {path.name}"
    try:
        d = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        return None, f"{path.name} is not valid JSON ({e})"
    return (d, None) if isinstance(d, dict) else (None, f"{path.name} is not a JSON object")


def _fmt(x, fmt: str) -> str:
    return "–" if x is None else format(x, fmt)


def _table(rows, head: tuple[str, str] | None = None) -> str:
    h = f"<tr><th>{_e(head[0])}</th><th>{_e(head[1])}</th></tr>" if head else ""
    body = "".join(f"<tr><td>{_e(k)}</td><td>{_e(v)}</td></tr>" for k, v in rows)
    return f"<table>{h}{body}</table>"


def machine_text(m: dict) -> str:
    """fit_summary.json's machine record in one line, e.g. "llvm, 2 threads of 2 cores, znver2 (8 lanes,
    vector gathers), tile layout 4/4/4/4"."""
    parts = [str(m.get("backend", "?")), f"{m.get('threads', '?')} threads of {m.get('cores', '?')} cores"]
    if m.get("cpu"):
        parts.append(f"{m['cpu']} ({m.get('vector_width', '?')} lanes, {m.get('gathers', '?')} gathers)")
    if m.get("tile_layout"):
        parts.append(f"tile layout {m['tile_layout']}")
    return ", ".join(parts)


def timing_rows(fit: dict | None, records: list[dict], eval_seconds: float | None) -> list[tuple[str, str]]:
    rows = []
    if fit is not None:
        if isinstance(fit.get("train_seconds"), (int, float)):
            rows.append(("training (s)", f"{fit['train_seconds']:.1f}"))
        for k, label in (("iterations", "iterations"), ("surfels", "surfels"), ("views", "views"),
                         ("mesh_faces", "mesh faces")):
            if k in fit:
                rows.append((label, str(fit[k])))
        if isinstance(fit.get("peak_rss_mb"), (int, float)):
            rows.append(("peak memory (MB)", f"{fit['peak_rss_mb']:.0f}"))
        mach = fit.get("machine")
        if isinstance(mach, dict):
            rows.append(("trained on", machine_text(mach)))
    rate = next((r["it_per_s"] for r in reversed(records) if isinstance(r.get("it_per_s"), (int, float))), None)
    if rate is not None:
        rows.append(("it/s (last logged)", f"{rate:.3g}"))
    if eval_seconds is not None:
        rows.append(("evaluation (s)", f"{eval_seconds:.1f}"))
    return rows


def write_summary(path: Path, metrics: dict, run_dir: Path, eval_seconds: float | None = None) -> None:
    """Write the page (atomically) for the metrics of `run_dir` (the dict evaluate() writes to metrics.json)."""
    run_dir = Path(run_dir)
    notes = []
    records: list[dict] = []
    if (run_dir / "log.jsonl").is_file():
        records, bad = read_log(run_dir / "log.jsonl")
        if bad:
            notes.append(f"log.jsonl: {bad} line(s) that are not a log record were left out")
        curve = loss_curve_svg(loss_series(records))
    else:
        curve = "<p>the run has no log.jsonl</p>"
    cfg, why_cfg = _json_file(run_dir / "config.json")
    fit, why_fit = _json_file(run_dir / "fit_summary.json")
    config = _table(flat_items(cfg), ("option", "value")) if cfg is not None else f"<p>{_e(why_cfg)}</p>"
    trows = timing_rows(fit, records, eval_seconds)
    timing = (_table(trows) if trows else "") + (f"<p>{_e(why_fit)}</p>" if why_fit else "")

    rows = _table((k, format(v, ".4g")) for k, v in metrics.items() if isinstance(v, float))
    views = "".join(f"<tr><td>{_e(p['view'])}</td><td>{_fmt(p['normal_mae_deg'], '.2f')}</td>"
                    f"<td>{_fmt(p['psnr_s0'], '.2f')}</td><td>{_fmt(p['aop_err_deg'], '.2f')}</td>"
                    f"<td>{_fmt(p['aop_flip_frac'], '.3f')}</td><td>{_fmt(p['dop_err'], '.4f')}</td>"
                    f"<td>{_fmt(p['specular_share'], '.3f')}</td><td>{_fmt(p.get('silhouette_iou'), '.4f')}</td>"
                    f"<td>{_fmt(p.get('hole_fill_frac'), '.4f')}</td></tr>" for p in metrics["per_view"])
    note = "".join(f"<p>{_e(n)}</p>" for n in notes)
    page = f"""<!doctype html><html><head><meta charset="utf-8"><title>polgs eval: {_e(run_dir.name)}</title>
<style>body{{font-family:sans-serif;margin:2em}} td,th{{padding:2px 10px;text-align:right}}
td:first-child,th:first-child{{text-align:left}}</style></head>
<body><h1>polgs evaluation: {_e(run_dir.name)}</h1>{rows}
<p>Rows of summary.png: GT normals | rendered normals | angular error (blue 0°, red ≥ 45°).</p>
<img src="summary.png" style="image-rendering:pixelated;width:60%">
<h2>Per view</h2><table><tr><th>view</th><th>normal MAE °</th><th>PSNR s0</th><th>AoP err °</th>
<th>AoP flip frac</th><th>DoP err</th><th>specular share</th><th>silhouette IoU</th><th>hole fill</th></tr>{views}</table>
<h2>Loss (log.jsonl)</h2>{curve}{note}
<h2>Timing (fit_summary.json)</h2>{timing}
<h2>Config (config.json)</h2>{config}
</body></html>"""
    write_atomic(path, lambda tmp: Path(tmp).write_text(page, encoding="utf-8"))
