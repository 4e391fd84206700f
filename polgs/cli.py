"""The `polgs` command: `polgs fit dataset/ -o run/` and `polgs eval run/ --gt dataset/`."""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

from . import __version__
from .atomic import clean_stale_parts, write_json_atomic
from .config import PRESETS, FitConfig, add_config_arguments, config_from_args, preset_config, validate
from .dataset import DatasetError


class UsageError(ValueError):
    """A bad option or option value (exit status 2, as argparse's own errors)."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line on stderr, not usage + message
        print(f"{self.prog}: error: {message}", file=sys.stderr)
        raise SystemExit(2)


def _fit_config(args) -> FitConfig:
    """The FitConfig of this fit: flags on top of the defaults, or (--resume) on top of the config the
    checkpoint was trained with (config.json when the checkpoint predates storing it)."""
    from .runinfo import checkpoint_meta

    out = Path(args.output)
    base = preset_config(getattr(args, "preset", "default"))
    if args.resume:
        ck = out / "checkpoint.npz"
        if not ck.is_file():
            raise FileNotFoundError(f"--resume: no checkpoint at {ck}")
        meta = checkpoint_meta(ck)
        src, d = (ck, meta.get("config")) if isinstance(meta.get("config"), dict) else (out / "config.json", None)
        if d is None and src.is_file():
            try:
                d = json.loads(src.read_text())
            except json.JSONDecodeError as e:
                raise DatasetError(f"{src} is not valid JSON: {e}") from None
        if d is not None:
            if not isinstance(d, dict):
                raise DatasetError(f"{src}: the config must be a JSON object")
            try:
                base = FitConfig.from_json(d)
            except (TypeError, ValueError) as e:
                raise DatasetError(f"{src}: {e}") from None
    try:
        cfg = config_from_args(args, base)
        cfg.resume = bool(args.resume)
        if args.no_pol:
            cfg.use_pol = False
        return validate(cfg)
    except ValueError as e:
        raise UsageError(str(e)) from None


def _check_optional_dependencies(cfg: FitConfig) -> None:
    """Fail at the start, not after the whole schedule, when an output needs a missing package."""
    if cfg.mesh != "none":
        from .mesh import _o3d

        try:
            _o3d()
        except RuntimeError as e:
            raise UsageError(f"--mesh {cfg.mesh}: {e}; or pass --mesh none") from None


def cmd_fit(args) -> int:
    from . import runinfo
    from .fit import Trainer
    from .outputs import write_outputs

    out = Path(args.output)
    if args.resume and args.force:
        raise UsageError("--resume and --force contradict each other (--force empties the run folder)")
    cfg = _fit_config(args)
    _check_optional_dependencies(cfg)
    if not args.resume:
        hint = "pass --resume to continue its checkpoint, " if (out / "checkpoint.npz").is_file() else ""
        runinfo.prepare_output(out, args.force, inputs=(args.dataset,), what="run folder", hint=hint)
    ds = _open(args.dataset, args.format, args.stokes_frame)
    t0 = time.perf_counter()
    trainer = Trainer(ds, out, cfg, progress=not args.quiet)
    if args.resume:  # refuse another dataset's checkpoint before anything in the run folder changes
        _, meta = runinfo.open_checkpoint(out / "checkpoint.npz", trainer.dataset_fp)
        runinfo.trim_log(out / "log.jsonl", int(meta["iteration"]))
        clean_stale_parts(out)  # temporary files of the killed run (one fit writes a run folder)
    runinfo.write_run_record(out, trainer.dataset_fp)
    write_json_atomic(out / "config.json", cfg.to_json())
    print(f"polgs fit: {len(trainer.views)} views {trainer.views[0].camera.width}x"
          f"{trainer.views[0].camera.height}, {trainer.model.n} surfels from the visual hull, "
          f"Dr.Jit backend {trainer.backend}", file=sys.stderr)
    trainer.run()
    t_train = time.perf_counter() - t0
    info = write_outputs(trainer, out, log=lambda s: print(s, file=sys.stderr))
    runinfo.write_run_record(out, trainer.dataset_fp, runinfo.render_hashes(out, [v.name for v in trainer.views]))
    import resource

    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux reports KiB
    info.update({"train_seconds": t_train, "iterations": trainer.iterations_done, "peak_rss_mb": peak_mb})
    write_json_atomic(out / "fit_summary.json", info)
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

    from .runinfo import prepare_output

    if args.exposure <= 0 or not math.isfinite(args.exposure):
        raise UsageError(f"--exposure must be a positive number, got {args.exposure}")
    if Path(args.output).resolve() == Path(args.input).resolve():
        raise UsageError(f"the output folder {args.output} is the input folder; convert into a new folder")
    if args.flavor == "pandora" and args.to != "pandora":
        raise UsageError("--flavor pandora needs --to pandora")
    ds = _open(args.input, args.format, args.stokes_frame)
    prepare_output(args.output, args.force, inputs=(args.input,))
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
    from .runinfo import check_run_against

    if args.points < 1:
        raise UsageError(f"--points must be at least 1, got {args.points}")
    gt = load_dataset(args.gt)
    check_run_against(args.run, gt)
    m = evaluate(args.run, gt, n_points=args.points)
    keys = ("normal_mae_deg", "chamfer", "chamfer_rel", "psnr_s0", "aop_err_deg", "dop_err")
    print("  ".join(f"{k}={m[k]:.4g}" for k in keys if isinstance(m.get(k), float)))
    print(f"polgs eval: wrote {Path(args.run) / 'metrics.json'}", file=sys.stderr)
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="polgs", description=__doc__)
    p.add_argument("--version", action="version", version=f"polgs {__version__}")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    f = sub.add_parser("fit", help="reconstruct a dataset with PolGS")
    f.add_argument("dataset", help="dataset folder (polgs format, or a foreign layout with --format)")
    f.add_argument("-o", "--output", required=True, help="run folder for the outputs")
    f.add_argument("--format", default=None, choices=["polgs", "nersp", "pandora", "raw"],
                   help="dataset layout (default: detected)")
    f.add_argument("--stokes-frame", default=None, choices=["world_z", "camera", "ours"],
                   help="frame of a NeRSP/PANDORA dataset's Stokes (default world_z, as their code assumes)")
    f.add_argument("--no-pol", action="store_true",
                   help="train without the polarization terms (L_pol, AoP azimuth loss): the paper's ablation")
    f.add_argument("--preset", choices=list(PRESETS), default="default",
                   help="starting configuration that the other flags change: default (256² on 2 cores), fast "
                        "(the 128²/24-view ablation loop: 3000 iterations), official (the official PolGS "
                        "code's model and 15k schedule) (default: default)")
    f.add_argument("--resume", action="store_true",
                   help="continue from run/checkpoint.npz (with the checkpoint's config; flags given override it)")
    f.add_argument("--force", action="store_true", help="empty a non-empty run folder first (default: refuse it)")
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
    c.add_argument("--flavor", default="both", choices=["both", "nersp", "polgs", "pandora"],
                   help="folder names: NeRSP's, the official PolGS loader's, or both; pandora (with --to pandora): "
                   "what PANDORA's own loader reads")
    c.add_argument("--exposure", type=float, default=1.0, help="multiply the written Stokes (keep s0 <~ 1 for PolGS)")
    c.add_argument("--force", action="store_true", help="empty a non-empty output folder first (default: refuse it)")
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


def _os_error(e: OSError) -> str:
    import errno

    where = f"{e.filename}: " if e.filename else ""
    msg = f"{where}{e.strerror or e}"
    if e.errno == errno.ENOSPC:
        msg += (" (every output is written to a temporary sibling and renamed, so a file needs its own size "
                "free again while it is replaced: a checkpoint needs twice its size)")
    return msg


def cmd_bench(args) -> int:
    from .bench import run_bench

    return run_bench(args)


def main(argv=None) -> int:
    """Every failure is one line on stderr: exit 2 for bad options, 1 for bad input or a failed fit,
    130 for Ctrl-C. POLGS_DEBUG=1 shows tracebacks."""
    from .backend import BackendError
    from .fit import TrainingError, TrainingInterrupted

    args = build_parser().parse_args(argv)
    prefix = f"polgs {args.command}"
    debug = bool(os.environ.get("POLGS_DEBUG"))
    try:
        return args.func(args)
    except UsageError as e:
        if debug:
            raise
        print(f"{prefix}: error: {e}", file=sys.stderr)
        return 2
    except TrainingInterrupted as e:
        print(f"{prefix}: {e}", file=sys.stderr)
        return 130
    except KeyboardInterrupt:
        print(f"{prefix}: interrupted", file=sys.stderr)
        return 130
    except (DatasetError, TrainingError, BackendError, FileNotFoundError, ValueError) as e:
        if debug:
            raise
        print(f"{prefix}: error: {_one_line(e)}", file=sys.stderr)
        return 1
    except OSError as e:  # unwritable or full disk, read-only folder, ...
        if debug:
            raise
        print(f"{prefix}: error: {_one_line(_os_error(e))}", file=sys.stderr)
        return 1
    except Exception as e:  # a bug or an unforeseen environment problem: still one line by default
        if debug:
            raise
        print(f"{prefix}: internal error: {type(e).__name__}: {_one_line(e)} (POLGS_DEBUG=1 shows the "
              "traceback)", file=sys.stderr)
        return 1


def _one_line(e) -> str:
    return " ".join(str(e).split()) or type(e).__name__


if __name__ == "__main__":
    sys.exit(main())
