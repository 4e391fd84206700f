"""`polgs bench OUT/`: fit and evaluate every dataset of a suite (or any folder of datasets).

docs/bench.md ("polgs bench") is the spec. One unit per dataset (polgs.executor, local pool or Ray),
each in a fresh worker process with its own thread budget, so its peak memory is its own. A unit is
`polgs.fit` (polgs/api.py: what `polgs fit` runs, with the same config flags) followed by `polgs.evaluate`;
its record (metrics, fit and eval seconds, peak RSS) is written last as runs/<name>/bench_record.json,
so a rerun skips every dataset that has one. The bench folder gets results.csv, results.md and
summary.html; bench.json pins the fit options, and a rerun with other options is refused.
"""

from __future__ import annotations

import csv
import dataclasses
import html
import io
import json
import resource
import tempfile
import time
from pathlib import Path

from .atomic import cannot_write, read_json_object, write_atomic
from .manifest import MANIFEST, read_manifest

RECORD = "bench_record.json"
BENCH_JSON = "bench.json"
COLUMNS = ("name", "status", "views", "width", "height", "normal_mae_deg", "chamfer_rel", "chamfer", "psnr_s0",
           "aop_err_deg", "dop_err", "fit_seconds", "eval_seconds", "peak_rss_mb", "iterations", "surfels", "error")


class BenchError(ValueError):
    """Bad bench input or a bench folder made with other options; one line."""


def find_datasets(root: Path) -> list[tuple[str, Path | None]]:
    """(name, dataset folder) of a suite folder (its manifest.json; unrendered entries get None) or of
    any folder holding datasets (root itself, or its subfolders with a dataset.json)."""
    root = Path(root)
    if not root.is_dir():
        raise BenchError(f"no folder at {root}")
    if (root / MANIFEST).is_file():
        entries = read_manifest(root, BenchError)["entries"]
        return [(e["name"], root / e["dataset"] if (root / e["dataset"] / "dataset.json").is_file() else None)
                for e in entries]
    if (root / "dataset.json").is_file():
        return [(root.name, root)]
    found = [(p.name, p) for p in sorted(root.iterdir()) if (p / "dataset.json").is_file()]
    if not found:
        raise BenchError(f"{root} holds no datasets (no manifest.json, no */dataset.json)")
    return found


def _read_record(path: Path) -> dict:
    """A finished unit's bench_record.json; BenchError naming the file and the key when it is damaged."""
    rec = read_json_object(path, BenchError)
    if not isinstance(rec.get("status"), str):
        raise BenchError(f"{path}: key 'status' must be a string, got {rec.get('status')!r:.40}; remove the file "
                         "to fit that dataset again")
    return rec


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux reports KiB


def fit_and_eval(dataset: str, run: str, fit_options: dict, points: int) -> dict:
    """polgs.api.fit of `dataset` into `run` with `fit_options` ({"config": FitConfig.to_json(), "run": the
    RunSettings but resume}; resumed from a checkpoint), then polgs.api.evaluate; writes and returns the run's
    record (the fit's status lines go to run/bench.log)."""
    from .api import evaluate, fit
    from .config import FitConfig, RunSettings
    from .dataset import load_dataset

    run_dir = Path(run)
    run_dir.mkdir(parents=True, exist_ok=True)
    resume = (run_dir / "checkpoint.npz").is_file()
    log = io.StringIO()
    t0 = time.perf_counter()
    # the bench owns its run folders: one without a checkpoint (a failed attempt) is emptied and refitted
    r = fit(dataset, run_dir, FitConfig.from_json(fit_options["config"]),
            RunSettings(**fit_options["run"], resume=resume), force=not resume,
            log=lambda line: log.write(f"polgs fit: {line}\n"))
    t_fit = time.perf_counter() - t0
    t0 = time.perf_counter()
    ds = load_dataset(dataset)
    m = evaluate(r, ds, points=points).values
    t_eval = time.perf_counter() - t0
    rec = {"status": "done", "views": len(ds.views), "width": ds.width, "height": ds.height,
           **{k: m.get(k) for k in ("normal_mae_deg", "chamfer_rel", "chamfer", "psnr_s0", "aop_err_deg", "dop_err")},
           "fit_seconds": t_fit, "eval_seconds": t_eval, "peak_rss_mb": _peak_rss_mb(),
           "iterations": r.summary.get("iterations"), "surfels": r.summary.get("surfels")}
    (run_dir / "bench.log").write_text(log.getvalue())
    text = json.dumps(rec, indent=1)
    write_atomic(run_dir / RECORD, lambda tmp: tmp.write_text(text))
    return rec


def bench_unit(dataset: str | None, run: str | None, fit_options: dict, points: int, payload: dict | None = None
               ) -> dict:
    """A bench unit: in place (paths on a shared file system), or with the dataset's files in `payload`
    (through the object store) fitted in a temporary folder whose run files are returned."""
    if payload is None:
        return {"record": fit_and_eval(dataset, run, fit_options, points), "files": None}
    from .executor import list_files, pack_files, unpack_files

    with tempfile.TemporaryDirectory(prefix="polgs-bench-") as tmp:
        unpack_files(Path(tmp) / "ds", payload)
        rec = fit_and_eval(str(Path(tmp) / "ds"), str(Path(tmp) / "run"), fit_options, points)
        names = [n for n in list_files(Path(tmp) / "run") if n != "checkpoint.npz"]
        return {"record": rec, "files": pack_files(Path(tmp) / "run", names)}


def _fmt(v) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def write_tables(out: Path, rows: list[dict], options: dict) -> None:
    """results.csv, results.md and summary.html of a bench folder."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, COLUMNS, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in COLUMNS})
    write_atomic(out / "results.csv", lambda tmp: tmp.write_text(buf.getvalue()))
    cols = [c for c in COLUMNS if c != "error"]
    md = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    md += ["| " + " | ".join(_fmt(r.get(c)) for c in cols) + " |" for r in rows]
    errs = [f"- {r['name']}: {r['error']}" for r in rows if r.get("error")]
    text = "\n".join(md) + "\n" + ("\nFailed or missing:\n\n" + "\n".join(errs) + "\n" if errs else "")
    write_atomic(out / "results.md", lambda tmp: tmp.write_text(text))
    opts = ", ".join(f"{k}={v}" for k, v in sorted(options.items()) if v is not None) or "defaults"
    head = "".join(f"<th>{html.escape(c)}</th>" for c in cols)
    body = []
    for r in rows:
        cells = "".join(f"<td>{html.escape(_fmt(r.get(c)))}</td>" for c in cols)
        body.append(f"<tr>{cells}</tr>")
    figs = []
    for r in rows:
        ev = out / "runs" / r["name"] / "eval"
        if (ev / "summary.png").is_file():
            n = html.escape(r["name"])
            figs.append(f'<h3><a href="runs/{n}/eval/summary.html">{n}</a></h3>'
                        f'<img src="runs/{n}/eval/summary.png" style="image-rendering:pixelated;width:40%">')
    page = f"""<!doctype html><html><head><meta charset="utf-8"><title>polgs bench</title>
<style>body{{font-family:sans-serif;margin:2em}} td,th{{padding:2px 8px;text-align:right}}</style></head>
<body><h1>polgs bench: {len([r for r in rows if r['status'] == 'done'])} of {len(rows)} datasets</h1>
<p>fit options: {html.escape(opts)}</p><table><tr>{head}</tr>{''.join(body)}</table>
{''.join(f'<p>{html.escape(e)}</p>' for e in errs)}
<h2>Per dataset (GT normals | rendered normals | angular error)</h2>{''.join(figs)}</body></html>
"""
    write_atomic(out / "summary.html", lambda tmp: tmp.write_text(page))


def run_bench(args) -> int:
    """The `polgs bench` command (args: polgs.cli.Bench)."""
    from .commandline import UsageError

    for name, v in (("--workers", args.workers), ("--threads", args.threads), ("--points", args.points)):
        if v is not None and v < 1:
            raise UsageError(f"{name} must be at least 1")
    if args.retries < 0:
        raise UsageError("--retries must be at least 0")
    from .limits import check, fit_needs

    check(fit_needs(args.config))  # every fit's sizes, before the bench folder is made
    root = Path(args.root)
    out = Path(args.output) if args.output else root / "bench"
    from .config import changes

    # the config and run settings of every fit (`polgs fit`'s flags), pinned in bench.json; threads: each
    # fit's share (0: the executor's pinning decides)
    run = {k: v for k, v in dataclasses.asdict(args.run).items() if k != "resume"}
    fit_options = {"config": args.config.to_json(), "run": {**run, "threads": args.threads or 0}}
    changed = changes(args.config)
    datasets = find_datasets(root)
    from .folderlock import held

    with held(out, "polgs bench", what="bench folder"):
        return _bench_locked(args, root, out, datasets, fit_options, changed)


def _bench_locked(args, root: Path, out: Path, datasets, fit_options: dict, changed: dict) -> int:
    """run_bench with the bench folder locked."""
    import sys

    from .executor import ExecutorError, Unit, list_files, pack_files, ray_init, run_units, unpack_files

    try:
        (out / "runs").mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise cannot_write(BenchError, "the bench folder", out, e) from None
    pin = out / BENCH_JSON
    if pin.is_file():
        old = read_json_object(pin, BenchError).get("fit_options")
        if not isinstance(old, dict):
            raise BenchError(f"{pin}: key 'fit_options' must be an object, got {old!r:.40}; remove the file "
                             "to start the bench over")
        if old != json.loads(json.dumps(fit_options)):
            from .summary import flat_items

            a, b = dict(flat_items(old)), dict(flat_items(json.loads(json.dumps(fit_options))))
            # by flat name (the flag's), densify.* with its prefix
            diff = sorted(".".join(k.split(".")[-2 if ".densify." in k else -1:]) for k in set(a) | set(b)
                          if a.get(k) != b.get(k))
            raise BenchError(f"{out} holds results made with other fit options ({', '.join(diff)}); use the same "
                             "options or another -o folder")
    else:
        text = json.dumps({"root": str(root.resolve()), "fit_options": fit_options, "points": args.points}, indent=1)
        write_atomic(pin, lambda tmp: tmp.write_text(text))
    in_place = args.executor == "local" or args.shared_fs
    todo, rows = [], {}
    for name, ds in datasets:
        run = out / "runs" / name
        if ds is None:
            rows[name] = {"name": name, "status": "missing", "error": "dataset not rendered (see the suite's manifest)"}
        elif (run / RECORD).is_file():
            rows[name] = {"name": name, **_read_record(run / RECORD)}
        else:
            rows[name] = {"name": name, "status": "pending"}
            todo.append((name, ds, run))
    print(f"polgs bench: {len(datasets)} datasets in {root}; {len(todo)} to fit, "
          f"{sum(r['status'] == 'done' for r in rows.values())} already done; executor {args.executor}",
          file=sys.stderr)
    ray = ray_init(args.address) if todo and not in_place else None
    units = []
    for name, ds, run in todo:
        payload = None if in_place else ray.put(pack_files(ds, list_files(ds)))
        units.append(Unit(name, bench_unit, (None if payload else str(ds.resolve()),
                                             None if payload else str(run.resolve()), fit_options, args.points,
                                             payload)))

    def on_result(unit, value):
        run = out / "runs" / unit.key
        if value["files"] is not None:
            unpack_files(run, dict(value["files"]), last=lambda n: n == RECORD)
        rows[unit.key] = {"name": unit.key, **value["record"]}
        write_tables(out, list(rows.values()), changed)  # the table grows as fits finish

    try:
        outcomes = run_units(units, args.executor, workers=args.workers, threads=args.threads, retries=args.retries,
                             address=args.address, on_result=on_result, fresh_process=True, desc="polgs bench")
    except ExecutorError as e:
        raise BenchError(str(e)) from None
    for o in outcomes:
        if not o.ok:
            rows[o.key] = {"name": o.key, "status": "failed", "error": o.errors[-1] if o.errors else "failed"}
    write_tables(out, list(rows.values()), changed)
    bad = [r for r in rows.values() if r["status"] != "done"]
    print(f"polgs bench: {len(rows) - len(bad)} of {len(rows)} datasets done; {out / 'results.md'}, "
          f"{out / 'summary.html'}", file=sys.stderr)
    if bad:
        raise BenchError(f"{len(bad)} of {len(rows)} datasets not done ({', '.join(r['name'] for r in bad[:5])}); "
                         "see results.md; rerun the same command to retry them")
    return 0
