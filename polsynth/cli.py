"""`polsynth render SCENE.xml -o OUT`: render a ground-truth polarimetric dataset (format v1).

Every failure is one `polsynth: error: ...` line on stderr, never a traceback, and no view is ever
half-written (DatasetWriter writes each view's marker last). Exit status as `polgs` (polgs/commandline.py):
2 for a bad option, 1 for bad input (missing or malformed XML, unknown plugin, no shapes, a folder holding
another render, unwritable output) or a failed render, 130 for Ctrl-C. Rerunning the same command
resumes: finished views are skipped. `--views-range a:b` renders a shard; the dataset is finalized
(dataset.json, cameras.npz, mesh.ply, envmap.exr) by whichever run finds every view done.
`polsynth suite SUITE.toml -o OUT` renders a benchmark suite as such shards (polsynth/suite.py, docs/suites.md).
"""

from __future__ import annotations

import hashlib
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from polgs.camera import Camera
from polgs.commandline import Parser, UsageError, handle_signals, run
from polgs.dataset import DatasetError, DatasetWriter

from . import __version__

DEFAULT_VARIANT = "llvm_ad_spectral_polarized"
CONFIG_FILE = "polsynth.json"
# settings that must agree between runs writing into one folder (resume, shards)
_PINNED = ("scene_sha256", "scene_files_sha256", "variant", "width", "height", "spp", "seed", "max_depth", "split",
           "camera", "sensor_model", "mosaic", "n_views", "camera_source", "elevation", "fov", "cameras_sha256")
MAX_DEPTH = 2**31 - 1  # the path integrator's max_depth is a 32-bit int in Mitsuba
MAX_VIEWS = 10000  # orbit rig views (a dataset of more views than this is a typo, not a plan)


class CliError(UsageError):
    """A bad option or option value (exit status 2); the message is one line."""


def _range(text: str, name: str, cast=float) -> tuple:
    try:
        a, b = text.split(":")
        return cast(a), cast(b)
    except ValueError:
        raise CliError(f"{name} must look like a:b, got {text!r}") from None


def build_parser() -> Parser:
    p = Parser(prog="polsynth", description="Ground-truth polarimetric datasets rendered with Mitsuba 3.")
    p.add_argument("--version", action="version", version=f"polsynth {__version__}")
    sub = p.add_subparsers(dest="command", required=True, parser_class=Parser)
    r = sub.add_parser("render", help="render SCENE.xml into a dataset folder (resumable)")
    r.add_argument("scene", help="Mitsuba 3 scene XML (meshes resolve relative to its folder)")
    r.add_argument("-o", "--output", required=True, help="dataset folder to write (created; resumed if present)")
    r.add_argument("--views", type=int, default=None,
                   help="render an orbit rig of N views (default: the XML's sensors, or 24 if it has none)")
    r.add_argument("--width", type=int, default=None, help="image width (default: the sensors' film, else 256)")
    r.add_argument("--height", type=int, default=None, help="image height (default: the sensors' film, else 256)")
    r.add_argument("--spp", type=int, default=256, help="samples per pixel (256+ for unbiased-looking DoP)")
    r.add_argument("--variant", default=DEFAULT_VARIANT, help="Mitsuba variant (cuda_ad_spectral_polarized on a "
                   "GPU, *_mono_polarized for grey)")
    r.add_argument("--seed", type=int, default=0, help="base seed (render noise and sensor noise)")
    r.add_argument("--max-depth", type=int, default=8, help="path length limit of the path integrator")
    r.add_argument("--views-range", default=None, metavar="A:B", help="render only views A..B-1 (a shard)")
    r.add_argument("--layout", choices=("polgs", "nersp", "pandora"), default="polgs",
                   help="also export the finished dataset in NeRSP's or PANDORA's layout (to OUT/<layout>/, "
                   "the Stokes in their world-z frame) for the official NeRSP/PolGS loaders")
    r.add_argument("--split", action="store_true", help="also write diffuse-only and specular-only Stokes")
    r.add_argument("--elevation", default="-10:60", metavar="LO:HI",
                   help="orbit rig elevation band in degrees (clamped to +-85; write --elevation=-20:70 "
                   "when LO is negative)")
    r.add_argument("--fov", type=float, default=40.0, help="orbit rig horizontal field of view, degrees")
    r.add_argument("--camera", choices=("ideal", "sensor"), default="ideal",
                   help="ideal: Mitsuba's Stokes; sensor: simulated polarization camera (noise, quantization)")
    g = r.add_argument_group("sensor model (--camera sensor)")
    g.add_argument("--full-well", type=float, default=10000.0, help="electrons at saturation")
    g.add_argument("--exposure", type=float, default=None,
                   help="mean electrons per unit of polarizer-filtered radiance (default: the full well)")
    g.add_argument("--read-noise", type=float, default=2.0, help="read noise, electrons rms")
    g.add_argument("--bits", type=int, choices=(8, 12), default=12, help="ADC bits")
    g.add_argument("--gain", type=float, default=None, help="DN per electron (default: full well -> top code)")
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
            raise CliError(f"{name} must be at least {lo}, got {v}")
    return run_suite(args.suite, args.output, executor=args.executor, workers=args.workers, threads=args.threads,
                     address=args.address, shared_fs=args.shared_fs, retries=args.retries,
                     views_per_unit=args.views_per_unit, dry_run=args.dry_run)


def main(argv: list[str] | None = None) -> int:
    """polsynth's exit status and error lines follow polgs/commandline.py (POLSYNTH_DEBUG=1 shows tracebacks)."""
    handle_signals()
    args = build_parser().parse_args(argv)
    from polgs.folderlock import LockError

    from .scene import SceneError
    from .suite import SuiteError

    return run("polsynth", args.func, args, debug_env="POLSYNTH_DEBUG",
               failures=(SceneError, SuiteError, DatasetError, LockError),
               interrupt_note="interrupted; rerun the same command to resume")


@dataclass
class Plan:
    cameras: list[Camera]
    source: str  # "xml" or "orbit"


def _plan_cameras(args, loaded) -> Plan:
    from .rig import camera_from_mitsuba, orbit_cameras

    if args.views is None and loaded.sensors:
        sizes = {(s.width, s.height) for s in loaded.sensors}
        if len(sizes) > 1 and (args.width is None or args.height is None):
            raise CliError(f"the XML's sensors have different film sizes {sorted(sizes)}; pass --width and --height")
        W0, H0 = next(iter(sizes))
        W, H = args.width or W0, args.height or H0
        return Plan([camera_from_mitsuba(s.to_world, s.x_fov, s.ppx, s.ppy, W, H) for s in loaded.sensors], "xml")
    n = 24 if args.views is None else args.views
    if not 1 <= n <= MAX_VIEWS:
        raise CliError(f"--views must be in 1..{MAX_VIEWS}, got {n}")
    if not 0 < args.fov < 180:
        raise CliError(f"--fov must be in (0, 180) degrees, got {args.fov}")
    lo, hi = _range(args.elevation, "--elevation")
    try:
        cams = orbit_cameras(n, loaded.bbox, args.width or 256, args.height or 256, args.fov, (lo, hi))
    except ValueError as e:
        raise CliError(str(e)) from None
    return Plan(cams, "orbit")


def _sensor_model(args):
    from .sensor import SensorModel

    if args.camera != "sensor":
        given = [f for f, v in (("--mosaic", args.mosaic), ("--exposure", args.exposure), ("--gain", args.gain))
                 if v not in (None, False)]
        if given:
            raise CliError(f"{', '.join(given)} only apply to --camera sensor")
        return None
    try:
        exposure = args.full_well if args.exposure is None else args.exposure  # 0 is an error, not "default"
        return SensorModel(full_well=args.full_well, exposure=exposure,
                           read_noise=args.read_noise, bits=args.bits, gain=args.gain)
    except ValueError as e:
        raise CliError(str(e)) from None


def _check_config(root: Path, config: dict) -> None:
    """First run writes polsynth.json; later runs (resume, shards) must use the same settings."""
    path = root / CONFIG_FILE
    if path.is_file():
        try:
            old = json.loads(path.read_text())
        except json.JSONDecodeError:
            raise DatasetError(f"{path} is corrupt; remove it or use a new output folder") from None
        diff = [k for k in _PINNED if old.get(k) != config.get(k)]
        if diff:
            raise DatasetError(f"{root} holds a render with other settings ({', '.join(diff)}); "
                           "use the same options or a new output folder")
    else:
        from polgs.atomic import save_json_atomic

        save_json_atomic(path, config)


def _has_content(folder: Path) -> bool:
    """Anything in `folder` besides an empty views/ (which a first run creates before its polsynth.json)."""
    from polgs.folderlock import is_lock_file

    for p in folder.iterdir():
        if not (is_lock_file(p.name) or p.name == "views" and p.is_dir() and not any(p.iterdir())):
            return True
    return False


def scene_files_sha256(loaded) -> dict[str, str]:
    """SHA-256 of every file the scene XML references (meshes, envmaps, textures), by its path in the XML."""
    out = {}
    for el in loaded.tree.getroot().iter("string"):
        v = el.get("value")
        if el.get("name") != "filename" or not v or "$" in v:
            continue
        p = Path(v) if Path(v).is_absolute() else loaded.path.parent / v
        if p.is_file():
            h = hashlib.sha256()
            with open(p, "rb") as f:
                for chunk in iter(lambda: f.read(1 << 20), b""):
                    h.update(chunk)
            out[v] = h.hexdigest()
    return dict(sorted(out.items()))


def _view_seed(seed: int, i: int) -> int:
    return (seed * 1000003 + i * 7919 + 1) % (1 << 32)


def cmd_render(args) -> int:
    from .scene import load_scene, variant_problem

    for name, v, lo in (("--spp", args.spp, 1), ("--max-depth", args.max_depth, 1), ("--seed", args.seed, 0)):
        if v < lo:  # every option before anything is written (a bad seed used to fail after view 0)
            raise CliError(f"{name} must be at least {lo}, got {v}")
    if args.max_depth > MAX_DEPTH:
        raise CliError(f"--max-depth must be at most {MAX_DEPTH} (Mitsuba's 32-bit integer), got {args.max_depth}")
    why = variant_problem(args.variant)
    if why:
        raise CliError(f"--variant {why}")
    for name, v in (("--width", args.width), ("--height", args.height)):
        if v is not None and v < 2:
            raise CliError(f"{name} must be at least 2")
    model = _sensor_model(args)
    out = Path(args.output)
    if out.exists() and not out.is_dir():
        raise DatasetError(f"output path {out} exists and is not a folder")
    if out.is_dir() and not (out / CONFIG_FILE).is_file() and _has_content(out):
        raise DatasetError(f"{out} is not empty and holds no {CONFIG_FILE}, so it is not a polsynth render to resume; "
                       "use a new output folder")
    scene_path = Path(args.scene)
    t0 = time.time()
    loaded = load_scene(scene_path, args.variant)
    import mitsuba as mi

    mi.set_log_level(mi.LogLevel.Error)
    plan = _plan_cameras(args, loaded)
    from polgs.limits import check, render_needs

    check(render_needs(plan.cameras[0].width, plan.cameras[0].height, args.spp))  # before anything is written
    n = len(plan.cameras)
    a, b = (0, n) if args.views_range is None else _range(args.views_range, "--views-range", int)
    if not (0 <= a < b <= n):
        raise CliError(f"--views-range {a}:{b} is outside 0:{n}")
    W, H = plan.cameras[0].width, plan.cameras[0].height
    cam_hash = hashlib.sha256(np.concatenate([np.r_[c.K.ravel(), c.w2c.ravel()] for c in plan.cameras])
                              .round(9).tobytes()).hexdigest()
    config = {
        "scene": str(loaded.path), "scene_sha256": hashlib.sha256(loaded.path.read_bytes()).hexdigest(),
        "scene_files_sha256": scene_files_sha256(loaded),
        "variant": args.variant, "width": W, "height": H, "spp": args.spp, "seed": args.seed,
        "max_depth": args.max_depth, "split": bool(args.split), "camera": args.camera,
        "sensor_model": model.to_json() if model else None, "mosaic": bool(args.mosaic),
        "n_views": n, "camera_source": plan.source,
        "elevation": args.elevation if plan.source == "orbit" else None,
        "fov": args.fov if plan.source == "orbit" else None, "cameras_sha256": cam_hash,
    }
    if model:
        config["camera"] = {"type": "sensor", **model.to_json()}
    from polgs.folderlock import held

    with held(out, "polsynth", span=(a, b), what="dataset folder"):  # shards of other views may run beside
        return _render_locked(args, loaded, plan, config, model, out, a, b, t0)


def _render_locked(args, loaded, plan, config: dict, model, out: Path, a: int, b: int, t0: float) -> int:
    n, W, H = len(plan.cameras), plan.cameras[0].width, plan.cameras[0].height
    writer = DatasetWriter(out, colors=("Y",) if "mono" in args.variant else ("R", "G", "B"))
    _check_config(out, config)
    names = [f"{i:04d}" for i in range(n)]
    todo = [i for i in range(a, b) if not writer.is_done(names[i])]
    skipped = (b - a) - len(todo)
    print(f"polsynth: {loaded.path.name}: {n} views ({plan.source}), {W}x{H}, {args.spp} spp, {args.variant}; "
          f"rendering {len(todo)} of views {a}:{b}" + (f" ({skipped} already done)" if skipped else ""),
          file=sys.stderr)
    for w in loaded.warnings:
        print(f"polsynth: warning: {w}", file=sys.stderr)
    if todo:
        _render_views(args, loaded, plan, names, todo, writer, model)
    done = sum(writer.is_done(nm) for nm in names)
    if done < n:
        print(f"polsynth: {n - done} of {n} views remain; run the other shards (or without --views-range) "
              f"to finish {out}", file=sys.stderr)
        return 0
    _finalize(args, loaded, plan, names, writer, model, config)
    print(f"polsynth: dataset complete: {out} ({n} views, {time.time() - t0:.1f} s)", file=sys.stderr)
    return 0


def _render_views(args, loaded, plan, names, todo, writer, model) -> None:
    from tqdm import tqdm

    from .preview import previews
    from .render import ViewRenderer
    from .sensor import ANGLES, mosaic, simulate

    cams = plan.cameras
    renderer = ViewRenderer(loaded, cams[0].width, cams[0].height, args.spp, args.max_depth, args.split)
    colors = renderer.colors
    for i in tqdm(todo, desc="polsynth", unit="view", file=sys.stderr, dynamic_ncols=True):
        v = renderer.render(cams[i], _view_seed(args.seed, i))
        if v.nonfinite:
            print(f"polsynth: warning: view {names[i]}: {v.nonfinite} NaN/inf Stokes values set to 0", file=sys.stderr)
        extras, pngs = {}, {}
        for kind, s in v.split.items():
            extras[kind] = {f"S{k}.{c}": s[k, ..., j] for k in range(4) for j, c in enumerate(colors)}
        stokes = v.stokes
        if model is not None:
            rng = np.random.default_rng([args.seed, i, 0x5E5])
            dn, stokes = simulate(v.stokes, model, rng)
            extras["polarizer"] = {f"I{a}.{c}": dn[a][..., j].astype(np.float32)
                                   for a in ANGLES for j, c in enumerate(colors)}
            extras["stokes_ideal"] = {f"S{k}.{c}": v.stokes[k, ..., j] for k in range(4) for j, c in enumerate(colors)}
            if args.mosaic:
                raw = mosaic(dn)
                pngs["mosaic"] = raw.astype(np.uint8 if model.bits <= 8 else np.uint16)
        writer.write_view(names[i], cams[i], stokes, v.mask, v.normal, v.depth, extras=extras,
                          previews=previews(stokes, v.mask), pngs=pngs)


def _finalize(args, loaded, plan, names, writer, model, config) -> None:
    import drjit as dr
    import mitsuba as mi

    from polgs.exr import write_exr

    from polgs.interop.outputs import write_mesh
    from .scene import gt_envmap, gt_mesh

    root = writer.root
    V, F = gt_mesh(loaded)
    write_mesh(root / "mesh.ply", V, F)
    env = gt_envmap(loaded)
    if env is not None:
        write_exr(root / "envmap.exr", {c: env[..., k] for k, c in enumerate("RGB")})
    em = dict(loaded.emitter or {})
    if "to_world" in em:
        em["to_world"] = np.asarray(em["to_world"]).tolist()
    lo, hi = loaded.bbox
    material = {"bsdfs": loaded.materials}
    if loaded.ior is not None:
        material["ior"] = loaded.ior
    meta = {
        "generator": {"name": "polsynth", "version": __version__, "mitsuba": mi.__version__,
                      "drjit": dr.__version__, "variant": args.variant,
                      "integrator": f"stokes(path, max_depth={args.max_depth}), box pixel filter",
                      "command": "polsynth " + " ".join(sys.argv[1:]) if sys.argv and "polsynth" in sys.argv[0] else None},
        "scene": {"file": str(loaded.path), "sha256": config["scene_sha256"]},
        "seed": args.seed, "spp": args.spp, "max_depth": args.max_depth,
        "view_seeds": "mitsuba seed of view i = (seed * 1000003 + 7919 i + 1) mod 2^32",
        "bbox": [lo.tolist(), hi.tolist()],
        "units": "scene units (as in the XML); Stokes in the renderer's radiance units",
        "material": material,
        "mesh": "mesh.ply",
        "mesh_note": "all scene shapes merged, world coordinates",
        "envmap": "envmap.exr" if env is not None else None,
        "envmap_convention": "lat-long, world frame: pixel (row j, col i) of H x W holds the radiance arriving "
        "from d = (sin t cos p, sin t sin p, cos t), t = pi (j + 0.5) / H, p = 2 pi (i + 0.5) / W "
        "(+z at the top row); values are Mitsuba's own envmap lookup in d (scale included)",
        "emitter": em,
        "geometry": "mask, normal (world shading normal) and depth (camera z) from one ray per pixel centre",
        "camera_source": plan.source,
        "camera_model": {"type": "ideal"} if model is None else {"type": "sensor", **model.to_json()},
        "split": None if not args.split else {
            "kinds": ["diffuse", "specular"],
            "method": "the scene re-rendered twice with BSDF lobes switched off (pplastic/plastic: the "
            "other reflectance set to 0; conductors/dielectrics are all specular) at the same seed, "
            "with directly visible emitters hidden (the background is 0 in both parts)",
            "exact": "diffuse + specular + background = total holds in expectation for single-bounce light only; "
            "interreflection paths that mix lobes appear in neither part",
        },
        "warnings": list(dict.fromkeys(loaded.warnings)),
    }
    ds = writer.finalize(names, meta)
    if args.layout != "polgs":  # also export for the official tools (polgs.interop)
        from polgs.interop import write_nersp, write_pandora

        out = root / args.layout
        (write_nersp if args.layout == "nersp" else write_pandora)(ds, out)
        print(f"polsynth: exported the dataset in {args.layout}'s layout to {out}", file=sys.stderr)


if __name__ == "__main__":
    sys.exit(main())
