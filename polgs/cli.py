"""The `polgs` command: reconstruct (`fit`), evaluate (`eval`), convert and benchmark polarimetric datasets.

Each subcommand is a dataclass below that tyro turns into flags; `polgs fit` embeds the RunSettings and
the FitConfig (polgs/config.py): one flag per field that is not hidden, DensifyConfig's under --densify.*,
the help from the field comments, defaults shown, each value checked by its field (polgs/checks.py).
`--preset NAME` picks the config the other flags change; `--resume` starts from the config the checkpoint
was trained with instead; `--set KEY=VALUE` then changes a hidden field (polgs/config.py `set_hidden`).
Exit status and error lines: polgs/commandline.py.
`fit`, `eval` (and `bench`'s units) are thin layers over the library calls `polgs.api.fit` and
`polgs.api.evaluate`: argument parsing, the progress bar, the one-line error.
"""

from __future__ import annotations

import dataclasses
import math
import shutil
import sys
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Annotated, Literal, Optional

import tyro
from tyro.conf import FlagCreatePairsOff, Positional, Suppress, UseAppendAction, arg

from . import __version__
from .api import check_resume_force, open_dataset, stderr_log
from .commandline import UsageError, handle_signals, run, tyro_cli
from .config import PRESETS, FitConfig, RunSettings, preset_config, set_hidden, validate
from .dataset import DatasetError

Layout = Optional[Literal["polgs", "nersp", "pandora", "raw"]]
StokesFrame = Optional[Literal["world_z", "camera", "ours"]]
DemosaicOpt = Optional[Literal["bilinear", "guided", "bin"]]  # polgs.interop.raw.DEMOSAIC_METHODS
Preset = Literal[tuple(PRESETS)]
Switch = Annotated[bool, FlagCreatePairsOff]  # a flag that turns something on (--force), no --no-force
Sets = Annotated[tuple[str, ...], UseAppendAction, arg(name="set", metavar="KEY=VALUE")]  # config.set_hidden


@dataclass
class BenchRun(RunSettings):
    """RunSettings of `polgs bench`: the fit's --threads is the bench's own (each fit's share of the CPUs)."""

    threads: Suppress[int] = 0
    resume: Suppress[bool] = False  # the bench resumes every unfinished fit that has a checkpoint


def as_config(cfg):
    """Parsed flags (a FitConfig or RunSettings) when every value passes its check; else a UsageError naming
    the flag."""
    try:
        return validate(cfg)
    except ValueError as e:
        raise UsageError(str(e)) from None


@dataclass
class Fit:
    """reconstruct a dataset with PolGS (run options, then the config: polgs/config.py, docs/method.md)"""

    dataset: Annotated[Positional[str], arg(metavar="DATASET")]  # dataset folder (any layout: --format)
    output: Annotated[str, arg(aliases=("-o",), metavar="RUN")]  # run folder for the outputs
    format: Annotated[Layout, arg(metavar="LAYOUT")] = None  # polgs|nersp|pandora|raw (None: detected)
    stokes_frame: Annotated[StokesFrame, arg(metavar="FRAME")] = None  # NeRSP/PANDORA: world_z|camera|ours
    demosaic: Annotated[DemosaicOpt, arg(metavar="METHOD")] = None  # raw: bilinear|guided|bin
    preset: Annotated[Preset, arg(metavar="NAME")] = "default"  # default|fast|official
    force: Switch = False  # empty a non-empty run folder first
    quiet: Switch = False  # no progress bar
    no_verify: Switch = False  # skip the SHA-256 check of the data
    sets: Sets = ()  # a hidden config key (docs/method.md)
    run: Annotated[RunSettings, arg(name="")] = field(default_factory=RunSettings)
    config: Annotated[FitConfig, arg(name="")] = field(default_factory=FitConfig)


@dataclass
class Convert:
    """convert a dataset between layouts (polgs, nersp, pandora)"""

    input: Annotated[Positional[str], arg(metavar="INPUT")]  # dataset folder of any known layout
    output: Annotated[Positional[str], arg(metavar="OUTPUT")]  # folder to write
    to: Literal["polgs", "nersp", "pandora"]  # layout to write
    format: Layout = None  # input layout (None: detected)
    stokes_frame: StokesFrame = None  # frame of a NeRSP/PANDORA input's Stokes (None: world_z)
    demosaic: DemosaicOpt = None  # raw mosaics: bilinear, guided (less AoP noise; docs/interop.md) or bin (half size); None: raw.json's, else bilinear
    flavor: Literal["both", "nersp", "polgs", "pandora"] = "both"  # folder names: NeRSP's, the official PolGS loader's, or both; pandora (with --to pandora): what PANDORA's own loader reads
    exposure: float = 1.0  # multiply the written Stokes (keep s0 <~ 1 for PolGS)
    force: Switch = False  # empty a non-empty output folder first (else refuse it)
    no_verify: Switch = False  # skip checking a polgs input's files against the SHA-256s its views/*.json recorded


@dataclass
class Eval:
    """metrics of a run against the dataset's ground truth"""

    run: Annotated[Positional[str], arg(metavar="RUN")]  # output folder of `polgs fit`
    gt: str  # the ground-truth dataset folder
    points: int = 100_000  # surface samples per mesh for Chamfer
    no_verify: Switch = False  # skip checking the GT files against the SHA-256s its views/*.json recorded


@dataclass
class Bench:
    """fit and evaluate every dataset of a suite (or a folder of datasets); every `polgs fit` config flag applies to all"""

    root: Annotated[Positional[str], arg(metavar="ROOT")]  # a `polsynth suite` folder (manifest.json) or any folder of datasets
    output: Annotated[Optional[str], arg(aliases=("-o",), metavar="BENCH")] = None  # bench folder (None: ROOT/bench): results.csv, results.md, summary.html, runs/<dataset>/
    executor: Literal["local", "ray"] = "local"  # local: a process pool on this machine; ray: one task per dataset on a Ray cluster
    address: Optional[str] = None  # Ray cluster address (None: start a local Ray cluster)
    workers: int = 1  # local fits at a time
    threads: Optional[int] = None  # threads per fit (None: local the CPUs / workers, Ray 1)
    shared_fs: Switch = False  # Ray tasks read the datasets and write the runs in place instead of moving them through the object store
    retries: int = 1  # retries of a failed fit before it is reported
    points: int = 100_000  # surface samples per mesh for Chamfer
    preset: Preset = "default"  # the config the other flags change (as `polgs fit --preset`)
    sets: Sets = ()  # a hidden config key (as `polgs fit --set`)
    run: Annotated[BenchRun, arg(name="")] = field(default_factory=BenchRun)
    config: Annotated[FitConfig, arg(name="")] = field(default_factory=FitConfig)


COMMANDS = {"fit": Fit, "convert": Convert, "eval": Eval, "bench": Bench}


def _resume_config(out: Path) -> FitConfig:
    """The config the checkpoint in `out` was trained with (stored in the checkpoint itself)."""
    from .checkpoint import CheckpointError, checkpoint_meta

    ck = out / "checkpoint.npz"
    if not ck.is_file():
        raise FileNotFoundError(f"--resume: no checkpoint at {ck}")
    d = checkpoint_meta(ck).get("config")
    if not isinstance(d, dict):
        raise CheckpointError(f"{ck} holds no config (an older polgs wrote it): fit into a new folder, or "
                           "start over with --force")
    try:
        return FitConfig.from_json(d)
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"{ck}: {e}") from None


def _parse(name: str, argv: list[str]):
    """`polgs NAME argv` as its dataclass. The flags change the preset's config, or with --resume (fit) the
    checkpoint's; `config` of the result is a validated FitConfig."""
    cls = COMMANDS[name]
    prog = f"polgs {name}"
    args = tyro_cli(cls, argv, prog, description=cls.__doc__)
    if not hasattr(args, "config"):
        return args
    base = None
    if name == "fit" and args.run.resume:
        check_resume_force(args.run.resume, args.force)  # before reading the checkpoint
        base = _resume_config(Path(args.output))
    elif args.preset != "default":
        base = preset_config(args.preset)
    if base is not None:  # the same flags again, on top of that config
        default = cls(**{f.name: tyro.MISSING for f in fields(cls) if _required(f)}, config=base)
        args = tyro_cli(cls, argv, prog, default=default, description=cls.__doc__)
    cfg = args.config
    for assignment in args.sets:  # the hidden keys, after the flags (their own flags are refused)
        try:
            cfg = set_hidden(cfg, assignment)
        except ValueError as e:
            raise UsageError(str(e)) from None
    return dataclasses.replace(args, run=as_config(args.run), config=as_config(cfg))


def _required(f) -> bool:
    return f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING


def cmd_fit(args: Fit) -> int:
    """`polgs fit` with args.config the FitConfig to train with, args.run how: polgs.api.fit."""
    from .api import fit

    fit(args.dataset, args.output, args.config, args.run, format=args.format, stokes_frame=args.stokes_frame,
        demosaic=args.demosaic, force=args.force, verify=not args.no_verify, progress=not args.quiet,
        log=stderr_log("polgs fit"))
    return 0


def cmd_convert(args) -> int:
    from .interop import save_as_polgs, write_nersp, write_pandora
    from .interop.pandora import pandora_downscale
    from .runfolder import prepare_output

    if args.exposure <= 0 or not math.isfinite(args.exposure):
        raise UsageError(f"--exposure must be a positive number, got {args.exposure}")
    if Path(args.output).resolve() == Path(args.input).resolve():
        raise UsageError(f"the output folder {args.output} is the input folder; convert into a new folder")
    if args.flavor == "pandora" and args.to != "pandora":
        raise UsageError("--flavor pandora needs --to pandora")
    ds = open_dataset(args.input, args.format, args.stokes_frame, args.demosaic, verify=not args.no_verify)
    d = pandora_downscale(ds) if args.flavor == "pandora" else 1  # the size rule, before the folder is made
    existed = Path(args.output).exists()
    out = prepare_output(args.output, args.force, inputs=(args.input,))
    try:  # the views are read while they are written: a bad input file shows up only here
        if args.to == "polgs":
            save_as_polgs(ds, args.output)
        elif args.to == "nersp":
            write_nersp(ds, args.output, flavor=args.flavor, exposure=args.exposure)
        else:
            write_pandora(ds, args.output, flavor=args.flavor, exposure=args.exposure)
    except BaseException:  # no half-written dataset: the folder was empty (or absent) before
        if not existed:
            shutil.rmtree(out, ignore_errors=True)
        else:
            for p in out.iterdir():
                shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink()
        raise
    print(f"polgs convert: wrote {len(ds.views)} views as {args.to} to {args.output}", file=sys.stderr)
    if args.to == "pandora" and args.flavor in ("both", "polgs"):  # docs/interop.md, NeRSP/PolGS npy layout
        print("polgs convert: note: for the official PolGS code prefer --to nersp (npy Stokes): its loader reads "
              "train_images_stokes/*.hdr with imageio, which without the FreeImage plugin returns them as 8-bit "
              "images, silently", file=sys.stderr)
    if args.flavor == "pandora":
        print(f"polgs convert: note: set `downscale: {d}` in PANDORA's config (data: downscale); the files are "
              f"2448x2048 with each pixel repeated {d}x{d}", file=sys.stderr)
    return 0


def cmd_eval(args) -> int:
    """`polgs eval`: polgs.evaluate (polgs/api.py); the headline metrics on stdout."""
    from .api import evaluate

    m = evaluate(args.run, args.gt, points=args.points, verify=not args.no_verify)
    print(m.line())
    print(f"polgs eval: wrote {m.path}", file=sys.stderr)
    return 0


def cmd_bench(args) -> int:
    from .bench import run_bench

    return run_bench(args)


def _usage() -> str:
    width = max(map(len, COMMANDS))
    lines = ["usage: polgs [--version] [-h] COMMAND ...", "", __doc__.split(chr(10))[0], "", "commands:"]
    lines += [f"  {n:<{width}}  {c.__doc__.split(' (')[0]}" for n, c in COMMANDS.items()]
    lines += ["", "polgs COMMAND --help lists its options (and their defaults)."]
    return "\n".join(lines)


def _dispatch(argv: list[str]) -> int:
    if not argv:
        raise UsageError(f"a command is required: {', '.join(COMMANDS)} (polgs --help says more)")
    if argv[0] in ("-h", "--help"):
        print(_usage())
        return 0
    if argv[0] == "--version":
        print(f"polgs {__version__}")
        return 0
    if argv[0] not in COMMANDS:
        raise UsageError(f"unknown command {argv[0]!r} (choose from {', '.join(COMMANDS)})")
    args = _parse(argv[0], argv[1:])
    return {"fit": cmd_fit, "convert": cmd_convert, "eval": cmd_eval, "bench": cmd_bench}[argv[0]](args)


def main(argv=None) -> int:
    """polgs's exit status and error lines follow polgs/commandline.py (POLGS_DEBUG=1 shows tracebacks)."""
    handle_signals()
    from .errors import BackendError, TrainingError, TrainingInterrupted
    from .folderlock import LockError

    argv = list(sys.argv[1:] if argv is None else argv)
    prog = "polgs" + (f" {argv[0]}" if argv and argv[0] in COMMANDS else "")
    return run(prog, _dispatch, argv, debug_env="POLGS_DEBUG",
               failures=(DatasetError, TrainingError, BackendError, LockError), interrupted=(TrainingInterrupted,))


if __name__ == "__main__":
    sys.exit(main())
