"""The `polgs` command: `polgs fit dataset/ -o run/` and `polgs eval run/ --gt dataset/`."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from .config import FitConfig, add_config_arguments, config_from_args


def cmd_fit(args) -> int:
    from .fit import Trainer
    from .outputs import write_outputs

    out = Path(args.output)
    base = None
    if args.resume and (out / "config.json").is_file():
        base = FitConfig.from_json(json.loads((out / "config.json").read_text()))
    cfg = config_from_args(args, base)
    cfg.resume = bool(args.resume)
    if args.no_pol:
        cfg.use_pol = False
    ds = _open(args.dataset, args.format, args.stokes_frame)
    t0 = time.perf_counter()
    trainer = Trainer(ds, out, cfg, progress=not args.quiet)
    cfg.save(out / "config.json")
    print(f"polgs fit: {len(trainer.views)} views {trainer.views[0].camera.width}x"
          f"{trainer.views[0].camera.height}, {trainer.model.n} surfels from the visual hull, "
          f"Dr.Jit backend {trainer.backend}", file=sys.stderr)
    trainer.run()
    t_train = time.perf_counter() - t0
    info = write_outputs(trainer, out, log=lambda s: print(s, file=sys.stderr))
    import resource

    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux reports KiB
    info.update({"train_seconds": t_train, "iterations": trainer.iterations_done, "peak_rss_mb": peak_mb})
    (out / "fit_summary.json").write_text(json.dumps(info, indent=1))
    print(f"polgs fit: done in {t_train:.0f} s; {info['surfels']} surfels; outputs in {out}", file=sys.stderr)
    return 0


def _open(path: str, fmt: str | None, stokes_frame: str | None):
    """Any known layout; the frame option applies to the foreign layouts that store a frame."""
    from .interop.detect import detect_layout, open_any

    layout = fmt or detect_layout(path)
    kw = {"frame": stokes_frame} if stokes_frame and layout in ("nersp", "pandora") else {}
    return open_any(path, format=layout, **kw)


def cmd_convert(args) -> int:
    from .interop import save_as_polgs, write_nersp, write_pandora

    ds = _open(args.input, args.format, args.stokes_frame)
    if args.to == "polgs":
        save_as_polgs(ds, args.output)
    elif args.to == "nersp":
        write_nersp(ds, args.output, flavor=args.flavor, exposure=args.exposure)
    else:
        write_pandora(ds, args.output, flavor=args.flavor, exposure=args.exposure)
    print(f"polgs convert: wrote {len(ds.views)} views as {args.to} to {args.output}", file=sys.stderr)
    return 0


def cmd_eval(args) -> int:
    from .dataset import load_dataset
    from .evaluate import evaluate

    m = evaluate(args.run, load_dataset(args.gt), n_points=args.points)
    keys = ("normal_mae_deg", "chamfer", "chamfer_rel", "psnr_s0", "aop_err_deg", "dop_err")
    print("  ".join(f"{k}={m[k]:.4g}" for k in keys if isinstance(m.get(k), float)))
    print(f"polgs eval: wrote {Path(args.run) / 'metrics.json'}", file=sys.stderr)
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="polgs", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)
    f = sub.add_parser("fit", help="reconstruct a dataset with PolGS")
    f.add_argument("dataset", help="dataset folder (polgs format, or a foreign layout with --format)")
    f.add_argument("-o", "--output", required=True, help="run folder for the outputs")
    f.add_argument("--format", default=None, choices=["polgs", "nersp", "pandora", "raw"],
                   help="dataset layout (default: detected)")
    f.add_argument("--stokes-frame", default=None, choices=["world_z", "camera", "ours"],
                   help="frame of a NeRSP/PANDORA dataset's Stokes (default world_z, as their code assumes)")
    f.add_argument("--no-pol", action="store_true", help="train without L_pol (the paper's ablation)")
    f.add_argument("--resume", action="store_true", help="continue from run/checkpoint.npz")
    f.add_argument("--quiet", action="store_true", help="no progress bar")
    add_config_arguments(f, skip=("resume", "use_pol"))
    f.set_defaults(func=cmd_fit)
    c = sub.add_parser("convert", help="convert a dataset between layouts (polgs, nersp, pandora)")
    c.add_argument("input", help="dataset folder of any known layout")
    c.add_argument("output", help="folder to write")
    c.add_argument("--to", required=True, choices=["polgs", "nersp", "pandora"])
    c.add_argument("--format", default=None, choices=["polgs", "nersp", "pandora", "raw"],
                   help="input layout (default: detected)")
    c.add_argument("--stokes-frame", default=None, choices=["world_z", "camera", "ours"],
                   help="frame of a NeRSP/PANDORA input's Stokes (default world_z)")
    c.add_argument("--flavor", default="both", choices=["both", "nersp", "polgs"],
                   help="folder names: NeRSP's, the official PolGS loader's, or both")
    c.add_argument("--exposure", type=float, default=1.0, help="multiply the written Stokes (keep s0 <~ 1 for PolGS)")
    c.set_defaults(func=cmd_convert)
    e = sub.add_parser("eval", help="metrics of a run against the dataset's ground truth")
    e.add_argument("run", help="output folder of `polgs fit`")
    e.add_argument("--gt", required=True, help="the ground-truth dataset folder")
    e.add_argument("--points", type=int, default=100_000, help="surface samples per mesh for Chamfer")
    e.set_defaults(func=cmd_eval)
    b = sub.add_parser("bench", help="fit and evaluate every dataset of a suite (or a folder of datasets)")
    b.add_argument("root", help="a `polsynth suite` folder (manifest.json) or any folder of datasets")
    b.add_argument("-o", "--output", default=None, help="bench folder (default ROOT/bench): results.csv, "
                   "results.md, summary.html, runs/<dataset>/")
    b.add_argument("--executor", choices=["local", "ray"], default="local",
                   help="local: a process pool on this machine; ray: one task per dataset on a Ray cluster")
    b.add_argument("--address", default=None, help="Ray cluster address (default: start a local Ray cluster)")
    b.add_argument("--workers", type=int, default=1, help="local fits at a time (default 1)")
    b.add_argument("--threads", type=int, default=None,
                   help="threads per fit (default: local the CPUs / workers, Ray 1)")
    b.add_argument("--shared-fs", action="store_true", help="Ray tasks read the datasets and write the runs in "
                   "place instead of moving them through the object store")
    b.add_argument("--retries", type=int, default=1, help="retries of a failed fit before it is reported")
    b.add_argument("--points", type=int, default=100_000, help="surface samples per mesh for Chamfer")
    b.add_argument("--no-pol", action="store_true", help="train every fit without L_pol")
    add_config_arguments(b, skip=("resume", "use_pol", "threads"))  # --threads above is each fit's budget
    b.set_defaults(func=cmd_bench)
    return p


def cmd_bench(args) -> int:
    from .bench import run_bench

    return run_bench(args)


def main(argv=None) -> int:
    from .backend import BackendError
    from .dataset import DatasetError
    from .fit import TrainingError

    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (DatasetError, TrainingError, BackendError, FileNotFoundError, ValueError) as e:
        if os.environ.get("POLGS_DEBUG"):
            raise
        print(f"polgs {args.command}: error: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
