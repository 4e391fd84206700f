"""`polsynth render SCENE.xml -o OUT`: render a ground-truth polarimetric dataset (format v1).

A thin layer over `polsynth.pipeline.render_dataset` (argument parsing, the progress bar, the one-line
error); the options are RenderSettings' fields, with its defaults. Every failure is one `polsynth: error: ...`
line on stderr, never a traceback, and no view is ever half-written (DatasetWriter writes each view's marker
last). Exit status as `polgs` (polgs/commandline.py):
2 for a bad option, 1 for bad input (missing or malformed XML, unknown plugin, no shapes, a folder holding
another render, unwritable output) or a failed render, 130 for Ctrl-C. Rerunning the same command
resumes: finished views are skipped. `--views-range a:b` renders a shard; the dataset is finalized
(dataset.json, cameras.npz, mesh.ply, envmap.exr) by whichever run finds every view done.
`polsynth suite SUITE.toml -o OUT` renders a benchmark suite as such shards (polsynth/suite.py, docs/suites.md).
"""

from __future__ import annotations

import dataclasses
import sys

from polgs.commandline import Parser, handle_signals, run
from polgs.dataset import DatasetError

from . import RenderError, __version__
from .pipeline import ORBIT_SIZE, ORBIT_VIEWS, RenderSettings, SettingsError, parse_range, render_dataset

D = RenderSettings()  # the defaults every option shows


def build_parser() -> Parser:
    p = Parser(prog="polsynth", description="Ground-truth polarimetric datasets rendered with Mitsuba 3.")
    p.add_argument("--version", action="version", version=f"polsynth {__version__}")
    sub = p.add_subparsers(dest="command", required=True, parser_class=Parser)
    r = sub.add_parser("render", help="render SCENE.xml into a dataset folder (resumable)")
    r.add_argument("scene", help="Mitsuba 3 scene XML (meshes resolve relative to its folder)")
    r.add_argument("-o", "--output", required=True, help="dataset folder to write (created; resumed if present)")
    r.add_argument("--views", type=int, default=D.views,
                   help=f"render an orbit rig of N views (default: the XML's sensors, or {ORBIT_VIEWS} if it has none)")
    r.add_argument("--width", type=int, default=D.width,
                   help=f"image width (default: the sensors' film, else {ORBIT_SIZE})")
    r.add_argument("--height", type=int, default=D.height,
                   help=f"image height (default: the sensors' film, else {ORBIT_SIZE})")
    r.add_argument("--spp", type=int, default=D.spp, help="samples per pixel (256+ for unbiased-looking DoP)")
    r.add_argument("--variant", default=D.variant, help="Mitsuba variant (cuda_ad_spectral_polarized on a "
                   "GPU, *_mono_polarized for grey)")
    r.add_argument("--seed", type=int, default=D.seed, help="base seed (render noise and sensor noise)")
    r.add_argument("--max-depth", type=int, default=D.max_depth, help="path length limit of the path integrator")
    r.add_argument("--views-range", default=None, metavar="A:B", help="render only views A..B-1 (a shard)")
    r.add_argument("--layout", choices=("polgs", "nersp", "pandora"), default=D.layout,
                   help="also export the finished dataset in NeRSP's or PANDORA's layout (to OUT/<layout>/, "
                   "the Stokes in their world-z frame) for the official NeRSP/PolGS loaders")
    r.add_argument("--split", action="store_true", help="also write diffuse-only and specular-only Stokes")
    r.add_argument("--elevation", default=D.elevation, metavar="LO:HI",
                   help="orbit rig elevation band in degrees (clamped to +-85; write --elevation=-20:70 "
                   "when LO is negative)")
    r.add_argument("--fov", type=float, default=D.fov, help="orbit rig horizontal field of view, degrees")
    r.add_argument("--camera", choices=("ideal", "sensor"), default=D.camera,
                   help="ideal: Mitsuba's Stokes; sensor: simulated polarization camera (noise, quantization)")
    g = r.add_argument_group("sensor model (--camera sensor)")
    g.add_argument("--full-well", type=float, default=D.full_well, help="electrons at saturation")
    g.add_argument("--exposure", type=float, default=D.exposure,
                   help="mean electrons per unit of polarizer-filtered radiance (default: the full well)")
    g.add_argument("--read-noise", type=float, default=D.read_noise, help="read noise, electrons rms")
    g.add_argument("--bits", type=int, choices=(8, 12), default=D.bits, help="ADC bits")
    g.add_argument("--gain", type=float, default=D.gain, help="DN per electron (default: full well -> top code)")
    g.add_argument("--mosaic", action="store_true", help="also write the raw 2x2 polarizer mosaic PNG")
    r.set_defaults(func=cmd_render)
    s = sub.add_parser("suite", help="expand a benchmark suite (TOML) into datasets and render them (resumable)")
    s.add_argument("suite", help="suite file (docs/suites.md)")
    s.add_argument("-o", "--output", required=True, help="suite folder: manifest.json and one dataset per entry")
    s.add_argument("--executor", choices=("local", "ray"), default="local",
                   help="local: a process pool on this machine; ray: tasks on a Ray cluster")
    s.add_argument("--address", default=None, help="Ray cluster address (e.g. auto, or ray://HOST:10001); "
                   "default: start a local Ray cluster")
    s.add_argument("--workers", type=int, default=None, help="local processes (default: one per CPU)")
    s.add_argument("--threads", type=int, default=None,
                   help="threads per worker or Ray task (default: local an equal share of the CPUs, Ray 1)")
    s.add_argument("--shared-fs", action="store_true",
                   help="Ray tasks write into OUT directly (OUT on a file system every node mounts) instead of "
                   "returning the views through the object store")
    s.add_argument("--retries", type=int, default=2, help="retries of a failed unit before it is reported")
    s.add_argument("--views-per-unit", type=int, default=None, help="views per work unit (default: the suite's, else 12)")
    s.add_argument("--dry-run", action="store_true", help="expand and write the manifest and scenes, render nothing")
    s.set_defaults(func=cmd_suite)
    return p


def cmd_suite(args) -> int:
    from .suite import run_suite

    for name, v, lo in (("--workers", args.workers, 1), ("--threads", args.threads, 1),
                        ("--views-per-unit", args.views_per_unit, 1), ("--retries", args.retries, 0)):
        if v is not None and v < lo:  # before anything is written (0 views per unit is not "the suite's")
            raise SettingsError(f"{name} must be at least {lo}, got {v}")
    return run_suite(args.suite, args.output, executor=args.executor, workers=args.workers, threads=args.threads,
                     address=args.address, shared_fs=args.shared_fs, retries=args.retries,
                     views_per_unit=args.views_per_unit, dry_run=args.dry_run)


def main(argv: list[str] | None = None) -> int:
    """polsynth's exit status and error lines follow polgs/commandline.py (POLSYNTH_DEBUG=1 shows tracebacks)."""
    handle_signals()
    args = build_parser().parse_args(argv)
    from polgs.folderlock import LockError

    from .suite import SuiteError

    return run("polsynth", args.func, args, debug_env="POLSYNTH_DEBUG",
               failures=(RenderError, SuiteError, DatasetError, LockError),
               interrupt_note="interrupted; rerun the same command to resume")


def cmd_render(args) -> int:
    """`polsynth render`: the options as RenderSettings, render_dataset's status lines on stderr."""
    s = RenderSettings(**{f.name: getattr(args, f.name) for f in dataclasses.fields(RenderSettings)
                          if f.name != "views_range"})
    if args.views_range is not None:
        s.views_range = parse_range(args.views_range, "--views-range", int)
    render_dataset(args.scene, args.output, s, log=lambda line: print(f"polsynth: {line}", file=sys.stderr),
                   progress=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
