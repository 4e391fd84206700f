"""Accuracy along one fit: the outputs of a single `polgs fit` written at several iterations on the way.

    python bench/curve.py DATASET OUT --at 1500 2250 3000 [--gt GT] -- [polgs fit flags]
    python bench/curve.py d/blob-128 curve-blob --at 1500 3000 -- --preset fast --threads 1 --seed 1

One Trainer trains to each iteration of --at in turn (the last one must be the fit's --iterations) and
writes a finished run folder at each, OUT/it01500, OUT/it03000, ... (renders, surfels, mesh, run record:
`polgs eval OUT/it01500 --gt DATASET` reads it). Writing the outputs does not touch the training state, so
the last folder is the uninterrupted fit's (tests/test_bench_curve.py checks it byte for byte) and every
stop is the same run, not a shorter schedule (`--iterations N` rescales the schedule: the learning-rate
decay, densification's end, docs/roundtrip.md "Half the schedule"). With --gt each folder is evaluated and
one row per stop is printed: normal MAE, Chamfer, AoP error and flips, the front depth's median bias.
`train_seconds` in OUT/itNNNNN/fit_summary.json is the training time up to the stop, without the outputs.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

COLUMNS = (("normal_mae_deg", "normal MAE (°)", 1.0), ("chamfer_rel", "Chamfer rel (%)", 100.0),
           ("aop_err_deg", "AoP err (°)", 1.0), ("aop_flip_frac", "AoP flip", 1.0),
           ("front_depth_bias_px_median", "front bias (px)", 1.0))


def stop_folder(out: Path, it: int) -> Path:
    return out / f"it{it:05d}"


def run_curve(dataset: Path, out: Path, at: list[int], fit_args: list[str], force: bool = False,
              log=print) -> list[Path]:
    """Train once with `polgs fit DATASET -o OUT fit_args`' config, writing a run folder at each iteration of
    `at` (increasing; the last the config's iterations). Returns the folders."""
    from polgs.api import begin_run_folder, finish_run_folder, machine, open_dataset
    from polgs.atomic import write_json_atomic
    from polgs.cli import _parse
    from polgs.commandline import UsageError
    from polgs.fit import Trainer
    from polgs.folderlock import held
    from polgs.runfolder import prepare_output

    args = _parse("fit", [str(dataset), "-o", str(out), *fit_args])
    cfg, run = args.config, args.run
    if run.resume:
        raise UsageError("--resume does not apply (one fit from the hull)")
    if not at or any(b <= a for a, b in zip(at, at[1:])) or at[0] < 1 or at[-1] != cfg.iterations:
        raise UsageError(f"--at must increase from 1 and end at the fit's --iterations ({cfg.iterations}), got "
                         f"{' '.join(map(str, at))}")
    ds = open_dataset(dataset, args.format, args.stokes_frame, args.demosaic)
    folders = []
    with held(out, "bench/curve.py", what="run folder"):
        prepare_output(out, force, inputs=(dataset,), what="run folder")
        trainer = Trainer(ds, out, cfg, run, progress=False)
        t_train = 0.0
        for it in at:
            t0 = time.perf_counter()
            trainer.run(until=it)
            t_train += time.perf_counter() - t0
            d = stop_folder(out, it)
            d.mkdir()
            begin_run_folder(d, trainer)
            info = finish_run_folder(d, trainer, log)
            info.update({"train_seconds": t_train, "iterations": it, "machine": machine()})
            write_json_atomic(d / "fit_summary.json", info)
            log(f"iteration {it}: {info['surfels']} surfels, {t_train:.0f} s of training; outputs in {d}")
            folders.append(d)
    return folders


def main(argv=None) -> int:
    """Exit status and one-line errors as polgs's own commands (polgs/commandline.py)."""
    from polgs.commandline import run
    from polgs.errors import DatasetError, TrainingError
    from polgs.folderlock import LockError

    argv = sys.argv[1:] if argv is None else list(argv)
    return run("bench/curve.py", _main, argv, debug_env="POLGS_DEBUG", failures=(DatasetError, TrainingError, LockError))


def _main(argv: list[str]) -> int:
    fit_args = argv[argv.index("--") + 1:] if "--" in argv else []
    own = argv[:argv.index("--")] if "--" in argv else argv
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dataset", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--at", type=int, nargs="+", required=True, help="iterations to write the outputs at")
    ap.add_argument("--gt", type=Path, help="evaluate each stop against this dataset (default: none)")
    ap.add_argument("--force", action="store_true", help="empty OUT first")
    a = ap.parse_args(own)
    folders = run_curve(a.dataset, a.out, a.at, fit_args, a.force)
    if a.gt is None:
        return 0
    from polgs.api import evaluate

    print("| iteration | " + " | ".join(c[1] for c in COLUMNS) + " |")
    print("|---|" + "---|" * len(COLUMNS))
    for it, d in zip(a.at, folders):
        m = evaluate(d, a.gt).values
        print(f"| {it} | " + " | ".join(f"{m[k] * s:.3f}" for k, _, s in COLUMNS) + " |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
