"""polgs as a library: `fit(dataset, out, config, settings) -> Run` and `evaluate(run, gt) -> Metrics`.

`config` (FitConfig) is what a fit learns with (saved in config.json and checkpoints), `settings`
(RunSettings) how this process runs it (backend, threads, resume, log and checkpoint intervals; never
saved): polgs/config.py. `polgs fit`, `polgs eval` and `polgs bench` are thin layers over the two calls
(argument parsing, the progress bar, the one-line error; polgs/cli.py, polgs/bench.py). A script needs
only this module: `from polgs.api import FitConfig, RunSettings, replace, fit, evaluate` (`polgs.fit` and
`polgs.evaluate` are the modules of the trainer and of the evaluation, so the calls live here). What they
write into the run folder: polgs/outputs.py; the guarantees (locks, refusals, interrupts) are the
commands' own: docs/guarantees.md.

Errors, each a one-line message that names the file, key or flag:
  SettingsError     a bad or contradicting setting (a polgs UsageError: the commands exit 2)
  DatasetError      a missing, malformed or other dataset (polgs/errors.py), a run not fitted on `gt`
  RunError          a run folder that cannot be used: not a finished fit, another run's (polgs/runfolder.py)
  TrainingError     the fit failed; TrainingInterrupted (a TrainingError): Ctrl-C / SIGTERM, with a checkpoint
  BackendError      the Dr.Jit backend cannot run here
  LockError         the run folder is in use by another command
"""

from __future__ import annotations

import contextlib
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from . import limits
from .atomic import clean_stale_parts, write_json_atomic
from .commandline import UsageError
from .config import FitConfig, RunSettings, replace, validate
from .errors import DatasetError
from .runfolder import RunError

__all__ = ["fit", "evaluate", "Run", "Metrics", "FitConfig", "RunSettings", "replace", "SettingsError", "DatasetError",
           "RunError", "open_dataset"]

HEADLINE = ("normal_mae_deg", "chamfer", "chamfer_rel", "psnr_s0", "aop_err_deg", "dop_err")
FRAMED_LAYOUTS = ("nersp", "pandora")  # the layouts whose Stokes frame --stokes-frame names


class SettingsError(UsageError):
    """A bad or contradicting setting of fit or evaluate; one line naming its flag."""


@dataclass
class Run:
    """A finished fit: its run folder, the config it was trained with and its fit_summary.json."""

    path: Path
    config: FitConfig
    summary: dict  # views, surfels, mesh faces, train_seconds, iterations, peak_rss_mb, machine


@dataclass
class Metrics:
    """A run's metrics against its ground truth (metrics.json; the protocols in polgs/metrics.py)."""

    path: Path  # the metrics.json written
    values: dict

    def __getitem__(self, key: str):
        return self.values[key]

    def line(self) -> str:
        """The headline metrics in one line, as `polgs eval` prints them."""
        return "  ".join(f"{k}={self.values[k]:.4g}" for k in HEADLINE if isinstance(self.values.get(k), float))


def _quiet(line: str) -> None:
    pass


def check_resume_force(resume: bool, force: bool) -> None:
    if resume and force:
        raise SettingsError("--resume and --force contradict each other (--force empties the run folder)")


def _check_optional_dependencies(cfg: FitConfig) -> None:
    """Fail at the start, not after the whole schedule, when an output needs a missing package."""
    if cfg.outputs.mesh != "none":
        from .mesh import _o3d

        try:
            _o3d()
        except RuntimeError as e:
            raise SettingsError(f"--mesh {cfg.outputs.mesh}: {e}; or pass --mesh none") from None


def open_dataset(path: str | os.PathLike, fmt: str | None = None, stokes_frame: str | None = None,
                 demosaic: str | None = None, verify: bool = True):
    """Any known layout; stokes_frame only for the foreign layouts that store a frame, demosaic for raw
    mosaics only (a SettingsError for any other layout, where the option would be ignored)."""
    from .interop.detect import detect_layout, open_any

    path = str(path)
    layout = fmt or detect_layout(path)
    if stokes_frame and layout not in FRAMED_LAYOUTS:
        raise SettingsError(f"--stokes-frame {stokes_frame}: {path} is a {layout} dataset, whose Stokes are in a "
                            f"known frame; the option applies to {' and '.join(FRAMED_LAYOUTS)} datasets only")
    kw = {"frame": stokes_frame} if stokes_frame else {}
    if demosaic is not None:
        if layout != "raw":
            raise SettingsError(f"--demosaic applies to raw polarization mosaics; {path} is a {layout} dataset")
        kw["demosaic_method"] = demosaic
    return open_any(path, format=layout, verify=verify, **kw)


def machine() -> dict:
    """Where a fit ran, to read its train_seconds by: the Dr.Jit backend and threads, the cores, the
    rasterizer's tile layout (docs/raster.md "Tile layout") and on LLVM the CPU that Dr.Jit compiles for,
    its packet width and the gather lowering (polgs.llvm_target)."""
    import drjit as dr

    from . import backend, llvm_target
    from .raster import tile_layout

    info = {"backend": backend.backend(), "threads": dr.thread_count(), "cores": os.cpu_count(),
            "tile_layout": str(tile_layout())}
    if info["backend"] == "llvm":
        info.update(cpu=llvm_target.target_cpu(), vector_width=llvm_target.vector_width(),
                    gathers=llvm_target.current())
    return info


def fit(dataset, out: str | os.PathLike, config: FitConfig | None = None, settings: RunSettings | None = None, *,
        format: str | None = None,
        stokes_frame: str | None = None, demosaic: str | None = None, force: bool = False, verify: bool = True,
        progress: bool = False, log: Callable[[str], None] | None = None) -> Run:
    """Fit `dataset` (a folder of any known layout, or an opened polgs Dataset) into the run folder `out` with
    `config` (default FitConfig()) and `settings` (default RunSettings(); settings.resume continues out's
    checkpoint, whose own config then applies: pass the checkpoint's). Every input is opened and checked
    before the run folder is locked (polgs/folderlock.py) and prepared (emptied by force=True): a mistyped
    dataset never costs the old run (docs/guarantees.md). `log` gets the status lines (no program prefix),
    `progress` shows a progress bar on stderr. Errors: the module docstring."""
    from .fit import TrainingInterrupted
    from .folderlock import held

    out = Path(out)
    cfg = FitConfig() if config is None else config
    run = RunSettings() if settings is None else settings
    try:
        validate(cfg)
        validate(run)
    except ValueError as e:
        raise SettingsError(str(e)) from None
    check_resume_force(run.resume, force)
    _check_optional_dependencies(cfg)
    try:
        limits.check(limits.fit_needs(cfg))
    except UsageError as e:
        raise SettingsError(str(e)) from None
    if isinstance(dataset, (str, os.PathLike)):
        ds, inputs = open_dataset(dataset, format, stokes_frame, demosaic, verify=verify), (dataset,)
    else:
        if format or stokes_frame or demosaic:
            raise SettingsError("format, stokes_frame and demosaic apply to a dataset folder, not an opened dataset")
        ds = dataset
        inputs = (ds.root,) if getattr(ds, "root", None) is not None else ()
    if cfg.objective.coarse_to_fine:  # the coarsest level fits the views: before the run folder is touched
        from .coarse import check_sizes

        try:
            check_sizes(cfg.objective.coarse_to_fine, ds.views)
        except ValueError as e:
            raise DatasetError(str(e)) from None
    log = log or _quiet
    with held(out, "polgs fit", what="run folder"), _thread_count_restored():
        try:
            return _fit_locked(ds, out, cfg, run, inputs, force, progress, log)
        except KeyboardInterrupt:  # SIGINT/SIGTERM outside the training loop (which checkpoints itself)
            ck = out / "checkpoint.npz"
            raise TrainingInterrupted("interrupted; " + (
                f"{ck} holds the last checkpoint: rerun with --resume to continue" if ck.is_file() else
                "no checkpoint was written yet: rerun the same command with --force to start over")) from None


@contextlib.contextmanager
def _thread_count_restored():
    """Dr.Jit's thread count as the caller had it, after the fit (the Trainer sets settings.threads for
    itself): a process left at one thread hangs Mitsuba's EXR reader and scene loader, Dr.Jit 1.5 /
    Mitsuba 3.9.1 (docs/suites.md "Executors (`polgs/executor.py`)")."""
    import drjit as dr

    threads = dr.thread_count()
    try:
        yield
    finally:
        if dr.thread_count() != threads:
            dr.set_thread_count(threads)


def _fit_locked(ds, out: Path, cfg: FitConfig, run: RunSettings, inputs: tuple, force: bool, progress: bool,
                log) -> Run:
    from .checkpoint import trim_log
    from .runfolder import prepare_output
    from .fit import Trainer

    resume = run.resume
    if not resume:
        hint = "pass --resume to continue its checkpoint, " if (out / "checkpoint.npz").is_file() else ""
        prepare_output(out, force, inputs=inputs, what="run folder", hint=hint)
    t0 = time.perf_counter()
    trainer = Trainer(ds, out, cfg, run, progress=progress)
    if resume:  # the Trainer refused another dataset's checkpoint before anything here changed
        trim_log(out / "log.jsonl", int(trainer.start_it))
        clean_stale_parts(out)  # temporary files of the killed run (one fit writes a run folder)
    begin_run_folder(out, trainer)
    log(f"{len(trainer.views)} views {trainer.views[0].camera.width}x"
        f"{trainer.views[0].camera.height}, {trainer.model.n} surfels "
        f"{f'from the checkpoint (iteration {trainer.start_it})' if resume else 'from the visual hull'}, "
        f"Dr.Jit backend {trainer.backend}")
    trainer.run()
    t_train = time.perf_counter() - t0
    info = finish_run_folder(out, trainer, log)
    import resource

    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux reports KiB
    info.update({"train_seconds": t_train, "iterations": trainer.iterations_done, "peak_rss_mb": peak_mb,
                 "machine": machine()})
    write_json_atomic(out / "fit_summary.json", info)
    log(f"done in {t_train:.0f} s; {info['surfels']} surfels; outputs in {out}")
    return Run(out, cfg, info)


def begin_run_folder(out: Path, trainer) -> None:
    """What a run folder holds before training: its run record (the dataset's fingerprint) and config.json."""
    from .runrecord import write_run_record

    write_run_record(out, trainer.dataset_fp)
    write_json_atomic(out / "config.json", trainer.cfg.to_json())


def finish_run_folder(out: Path, trainer, log) -> dict:
    """The outputs of `trainer` as it stands (renders, environment, mesh, surfels: polgs.outputs) and the run
    record with the renders' hashes; returns write_outputs' summary (fit_summary.json is the caller's)."""
    from .outputs import write_outputs
    from .runrecord import render_hashes, write_run_record

    info = write_outputs(trainer, out, log=log)
    write_run_record(out, trainer.dataset_fp, render_hashes(out, [v.name for v in trainer.views]))
    return info


def evaluate(run: Run | str | os.PathLike, gt, *, points: int = 100_000, verify: bool = True) -> Metrics:
    """Metrics of a finished fit (a Run or its folder) against the ground truth `gt` (a polgs dataset folder
    or an opened Dataset): refuses a run fitted on another dataset, then writes run/metrics.json and run/eval/
    (polgs/evaluate.py). `points`: surface samples per mesh for Chamfer. Errors: the module docstring."""
    from .dataset import load_dataset
    from .evaluate import evaluate as evaluate_run
    from .runrecord import check_run_against

    if points < 1:
        raise SettingsError(f"--points must be at least 1, got {points}")
    run_dir = run.path if isinstance(run, Run) else Path(run)
    gt_ds = load_dataset(gt, verify=verify) if isinstance(gt, (str, os.PathLike)) else gt
    check_run_against(run_dir, gt_ds)
    return Metrics(run_dir / "metrics.json", evaluate_run(run_dir, gt_ds, n_points=points))


def stderr_log(prog: str) -> Callable[[str], None]:
    """A `log` for fit/evaluate that prints each status line as `PROG: line` on stderr (what the commands do)."""
    return lambda line: print(f"{prog}: {line}", file=sys.stderr)
