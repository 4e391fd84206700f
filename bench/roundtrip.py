"""Round-trip benchmark and ablation runner: render scenes, fit each with every variant and seed, evaluate.

    python bench/roundtrip.py [--scenes blob knot vase] [--size 256] [--views 36] [--spp 256]
                              [--variants pol nopol 'aop=--lambda-aop 0.5'] [--seeds 0 1 2]
                              [--jobs 2] [--iterations N] [--out out/roundtrip] [--table docs/roundtrip.md]

A variant is NAME or NAME=FLAGS: `pol` (the default `polgs fit`), `nopol` (`--no-pol`) and `hull` (the
opaque visual hull, diffuse only, no training: the honest baseline) are built in;
any other NAME=FLAGS passes FLAGS to `polgs fit`. Scenes are built-in names (scenes/*.xml: blob,
knot, vase, bowl, mixed, gear) or paths to scene XMLs.
With --jobs N > 1, N fits run side by side, each with `--threads 1` (bit-reproducible on LLVM; see
docs/method.md, "Determinism"); with --jobs 1 each fit uses every core (not reproducible bit for bit).
Each fit runs in its own process, so its time and peak memory (max RSS) are its own. Rows with several
seeds are reported as mean ± std. The table is Markdown, with the machine and the settings.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
# pol: the default fit; nopol: without the polarimetric terms; hull: the honest baseline, no training (the
# opaque visual hull the fit starts from, diffuse only; its flags come last, so --iterations 0 wins)
BUILTIN = {"pol": [], "nopol": ["--no-pol"], "hull": ["--iterations", "0", "--init-opacity", "0.99", "--lobe", "diffuse"]}
METRICS = ("normal_mae_deg", "chamfer_rel", "psnr_s0", "aop_err_deg", "aop_flip_frac", "dop_err",
           "specular_share", "gt_specular_share", "depth_bias_px_median", "median_depth_bias_px_median",
           "first_hit_depth_bias_px_median", "first_hit_opacity_median")


def run(cmd: list[str], log: Path | None = None) -> None:
    print("+", " ".join(map(str, cmd)), flush=True)
    if log is None:
        subprocess.run(cmd, check=True)
        return
    with open(log, "w") as f:
        r = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT)
    if r.returncode != 0:
        raise RuntimeError(f"{cmd[2:4]} failed (rc {r.returncode}); see {log}")


def parse_variant(v: str) -> tuple[str, list[str]]:
    name, _, flags = v.partition("=")
    if not _:
        if name not in BUILTIN:
            raise SystemExit(f"roundtrip: unknown variant {name!r}; give NAME=FLAGS for a custom one")
        return name, BUILTIN[name]
    return name, shlex.split(flags)


def scene_xml(scene: str) -> tuple[str, Path]:
    p = Path(scene)
    if p.suffix == ".xml":
        return p.stem, p.resolve()
    return scene, ROOT / "scenes" / f"{scene}.xml"


def fit_one(ds: Path, rd: Path, flags: list[str], seed: int, args) -> dict:
    cmd = [sys.executable, "-m", "polgs.cli", "fit", str(ds), "-o", str(rd), "--quiet", "--seed", str(seed)]
    if rd.exists():
        cmd.append("--force")
    if args.iterations:
        cmd += ["--iterations", str(args.iterations)]
    if args.jobs > 1:
        cmd += ["--threads", "1"]
    cmd += flags
    rd.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    run(cmd, rd.parent / f"{rd.name}.log")
    wall = time.perf_counter() - t0
    run([sys.executable, "-m", "polgs.cli", "eval", str(rd), "--gt", str(ds)], rd.parent / f"{rd.name}.eval.log")
    m = json.loads((rd / "metrics.json").read_text())
    s = json.loads((rd / "fit_summary.json").read_text())
    return {"wall_s": wall, "train_seconds": s["train_seconds"], "peak_rss_mb": s["peak_rss_mb"],
            "surfels": s["surfels"], **{k: m.get(k) for k in METRICS}}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", nargs="+", default=["blob", "knot", "vase"])
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--views", type=int, default=36)
    ap.add_argument("--spp", type=int, default=256)
    ap.add_argument("--iterations", type=int, default=None, help="default: polgs fit's default schedule")
    ap.add_argument("--variants", nargs="+", default=["pol", "nopol", "hull"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0])
    ap.add_argument("--jobs", type=int, default=1, help="fits side by side (each --threads 1 when > 1)")
    ap.add_argument("--out", default=str(ROOT / "out" / "roundtrip"))
    ap.add_argument("--table", default=str(ROOT / "docs" / "roundtrip.md"))
    args = ap.parse_args()
    out = Path(args.out)
    variants = [parse_variant(v) for v in args.variants]
    units = []
    for scene in args.scenes:
        name, xml = scene_xml(scene)
        ds = out / f"{name}-data"
        if not (ds / "dataset.json").is_file():
            run([sys.executable, "-m", "polsynth.cli", "render", str(xml), "-o", str(ds), "--views", str(args.views),
                 "--width", str(args.size), "--height", str(args.size), "--spp", str(args.spp), "--split"])
        for vname, flags in variants:
            for seed in args.seeds:
                units.append((name, vname, seed, ds, out / f"{name}-{vname}-s{seed}", flags))
    results_path = out / "results.json"
    rows = json.loads(results_path.read_text()) if results_path.is_file() else []
    done = {(r["scene"], r["variant"], r["seed"]) for r in rows}
    todo = [u for u in units if u[:3] not in done]

    def work(u):
        name, vname, seed, ds, rd, flags = u
        return {"scene": name, "variant": vname, "seed": seed, "flags": " ".join(flags),
                **fit_one(ds, rd, flags, seed, args)}

    with ThreadPoolExecutor(max(args.jobs, 1)) as pool:
        for row in pool.map(work, todo):
            rows.append(row)
            results_path.write_text(json.dumps(rows, indent=1))
            write_table(rows, args)
    write_table(rows, args)
    print(Path(args.table).read_text())
    return 0


def _fmt(vals: list, fmt: str, scale: float = 1.0) -> str:
    v = np.array([x for x in vals if x is not None], np.float64) * scale
    if v.size == 0:
        return "–"
    if v.size == 1:
        return format(v[0], fmt)
    return f"{format(v.mean(), fmt)} ± {format(v.std(ddof=1), fmt)}"


def write_table(rows: list[dict], args) -> None:
    cpu = platform.processor() or platform.machine()
    mode = (f"{args.jobs} fits side by side, each `--threads 1` (bit-reproducible)" if args.jobs > 1
            else "one fit at a time on all cores")
    lines = [
        "# Round-trip benchmark",
        "",
        f"Machine: {os.cpu_count()} CPU cores ({cpu}), Dr.Jit LLVM backend, {mode}. Settings: {args.size}² images, "
        f"{args.views} views, {args.spp} spp ground truth, `polgs fit` default schedule"
        + (f" with --iterations {args.iterations}" if args.iterations else "") + ".",
        "Generated by `python bench/roundtrip.py`; metrics protocols in `polgs/metrics.py`. Several seeds: mean ± std.",
        "",
        "| scene | variant | flags | seeds | normal MAE (°) | Chamfer rel (%) | PSNR s0 | AoP err (°) | AoP flip | DoP err | spec share (GT) | depth bias (px) | median-depth bias (px) | first-hit depth bias (px) | first-hit opacity | fit wall (s) | peak RSS (MB) | surfels |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    groups: dict = {}
    for r in rows:
        groups.setdefault((r["scene"], r["variant"]), []).append(r)
    for (scene, variant), rs in groups.items():
        col = lambda k: [r.get(k) for r in rs]  # noqa: E731
        gt = _fmt(col("gt_specular_share"), ".3f")
        lines.append(f"| {scene} | {variant} | `{rs[0].get('flags', '') or '(default)'}` | "
                     f"{','.join(str(r['seed']) for r in rs)} | {_fmt(col('normal_mae_deg'), '.2f')} | "
                     f"{_fmt(col('chamfer_rel'), '.3f', 100)} | {_fmt(col('psnr_s0'), '.2f')} | "
                     f"{_fmt(col('aop_err_deg'), '.1f')} | {_fmt(col('aop_flip_frac'), '.3f')} | "
                     f"{_fmt(col('dop_err'), '.3f')} | {_fmt(col('specular_share'), '.3f')} ({gt}) | "
                     f"{_fmt(col('depth_bias_px_median'), '+.2f')} | {_fmt(col('median_depth_bias_px_median'), '+.2f')} | "
                     f"{_fmt(col('first_hit_depth_bias_px_median'), '+.2f')} | "
                     f"{_fmt(col('first_hit_opacity_median'), '.2f')} | "
                     f"{_fmt(col('wall_s'), '.0f')} | {_fmt(col('peak_rss_mb'), '.0f')} | {_fmt(col('surfels'), '.0f')} |")
    Path(args.table).parent.mkdir(parents=True, exist_ok=True)
    Path(args.table).write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    sys.exit(main())
