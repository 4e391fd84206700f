"""`render_dataset(scene, out, settings)`: the render pipeline as a library call (`polsynth render` is a thin
layer over it: argument parsing, the progress bar, the one-line error; `polsynth suite` calls it per work unit).

A render writes a polgs dataset (format v1, docs/dataset-format.md) into `out`: the views, then, once every
view is done, dataset.json, cameras.npz, mesh.ply and envmap.exr. No view is ever half-written
(DatasetWriter writes each view's marker last). Calling it again with the same settings resumes: finished
views are skipped. `RenderSettings.views_range = (a, b)` renders a shard; the dataset is finalized by
whichever call finds every view done. `out/polsynth.json` pins the settings: a later call with other
settings is refused (`check_config`).

Errors: `RenderError` (polsynth/__init__.py) and its kinds: `SettingsError` a bad setting (also a
polgs UsageError: `polsynth render` exits 2), `polsynth.scene.SceneError` a scene that cannot be used, plain
`RenderError` an output folder that cannot be used (not a folder, another render's, a corrupt
polsynth.json); polgs's `DatasetError` and `LockError` (a folder in use) come through as they are.
"""

from __future__ import annotations

import hashlib
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from polgs.camera import Camera
from polgs.commandline import UsageError
from polgs.dataset import Dataset, DatasetWriter
from polgs.digest import camera_key, file_sha256

from . import RenderError, __version__

DEFAULT_VARIANT = "llvm_ad_spectral_polarized"
CONFIG_FILE = "polsynth.json"
# settings that must agree between runs writing into one folder (resume, shards)
_PINNED = ("scene_sha256", "scene_files_sha256", "variant", "width", "height", "spp", "seed", "max_depth", "split",
           "camera", "sensor_model", "mosaic", "n_views", "camera_source", "elevation", "fov", "cameras_sha256")
MAX_DEPTH = 2**31 - 1  # the path integrator's max_depth is a 32-bit int in Mitsuba
MAX_VIEWS = 10000  # orbit rig views (a dataset of more views than this is a typo, not a plan)
ORBIT_VIEWS = 24  # views of the orbit rig when neither the settings nor the XML give any
ORBIT_SIZE = 256  # image width and height of the orbit rig when the settings give none


class SettingsError(RenderError, UsageError):
    """A bad render setting or a contradiction between settings; the message is one line naming its flag."""


@dataclass
class RenderSettings:
    """Everything a render can be told: one home for the defaults of `polsynth render` and `polsynth suite`.
    Each field is the `polsynth render` option of the same name ('_' as '-')."""

    views: int | None = None  # orbit rig of N views (None: the XML's sensors, or ORBIT_VIEWS if it has none)
    width: int | None = None  # image width (None: the sensors' film, else ORBIT_SIZE)
    height: int | None = None  # image height (None: the sensors' film, else ORBIT_SIZE)
    spp: int = 256  # samples per pixel (256+ for unbiased-looking DoP)
    variant: str = DEFAULT_VARIANT  # Mitsuba variant
    seed: int = 0  # base seed (render noise and sensor noise)
    max_depth: int = 8  # path length limit of the path integrator
    views_range: tuple[int, int] | None = None  # render only views a..b-1 (a shard)
    layout: str = "polgs"  # also export the finished dataset in "nersp"'s or "pandora"'s layout (to OUT/<layout>/)
    split: bool = False  # also write diffuse-only and specular-only Stokes
    elevation: str | tuple[float, float] = "-10:60"  # orbit rig elevation band in degrees, "LO:HI" or (lo, hi)
    fov: float = 40.0  # orbit rig horizontal field of view, degrees
    camera: str = "ideal"  # ideal: Mitsuba's Stokes; sensor: simulated polarization camera (the fields below)
    full_well: float = 10000.0  # electrons at saturation
    exposure: float | None = None  # mean electrons per unit of polarizer-filtered radiance (None: the full well)
    read_noise: float = 2.0  # read noise, electrons rms
    bits: int = 12  # ADC bits (8 or 12)
    gain: float | None = None  # DN per electron (None: full well -> top code)
    mosaic: bool = False  # also write the raw 2x2 polarizer mosaic PNG


@dataclass
class RenderResult:
    """What one render_dataset call left in `path`: `dataset` once every view is done (else None)."""

    path: Path
    n_views: int
    views_done: int  # views finished in the folder (this call's and earlier ones)
    rendered: int  # views this call rendered
    dataset: Dataset | None

    @property
    def complete(self) -> bool:
        return self.dataset is not None


def parse_range(text: str, name: str, cast=float) -> tuple:
    """"a:b" as (cast(a), cast(b)); SettingsError naming `name` otherwise."""
    try:
        a, b = text.split(":")
        return cast(a), cast(b)
    except ValueError:
        raise SettingsError(f"{name} must look like a:b, got {text!r}") from None


def _elevation_text(s: RenderSettings) -> str:
    """The elevation band as polsynth.json pins it: the text as given, or "lo:hi" of a pair."""
    e = s.elevation
    if isinstance(e, str):
        return e
    try:
        lo, hi = e
    except (TypeError, ValueError):
        raise SettingsError(f"--elevation must be a pair (lo, hi) or 'lo:hi', got {e!r}") from None
    return f"{lo}:{hi}"


@dataclass
class Plan:
    cameras: list[Camera]
    source: str  # "xml" or "orbit"


def _plan_cameras(s: RenderSettings, loaded) -> Plan:
    from .rig import camera_from_mitsuba, orbit_cameras

    if s.views is None and loaded.sensors:
        sizes = {(c.width, c.height) for c in loaded.sensors}
        if len(sizes) > 1 and (s.width is None or s.height is None):
            raise SettingsError(f"the XML's sensors have different film sizes {sorted(sizes)}; pass --width and --height")
        W0, H0 = next(iter(sizes))
        W, H = s.width or W0, s.height or H0
        return Plan([camera_from_mitsuba(c.to_world, c.x_fov, c.ppx, c.ppy, W, H) for c in loaded.sensors], "xml")
    n = ORBIT_VIEWS if s.views is None else s.views
    if not 1 <= n <= MAX_VIEWS:
        raise SettingsError(f"--views must be in 1..{MAX_VIEWS}, got {n}")
    if not 0 < s.fov < 180:
        raise SettingsError(f"--fov must be in (0, 180) degrees, got {s.fov}")
    lo, hi = parse_range(_elevation_text(s), "--elevation")
    try:
        cams = orbit_cameras(n, loaded.bbox, s.width or ORBIT_SIZE, s.height or ORBIT_SIZE, s.fov, (lo, hi))
    except ValueError as e:
        raise SettingsError(str(e)) from None
    return Plan(cams, "orbit")


def _sensor_model(s: RenderSettings):
    from .sensor import SensorModel

    if s.camera not in ("ideal", "sensor"):
        raise SettingsError(f"--camera must be ideal or sensor, got {s.camera!r}")
    if s.camera != "sensor":
        given = [f for f, v in (("--mosaic", s.mosaic), ("--exposure", s.exposure), ("--gain", s.gain))
                 if v not in (None, False)]
        if given:
            raise SettingsError(f"{', '.join(given)} only apply to --camera sensor")
        return None
    try:
        exposure = s.full_well if s.exposure is None else s.exposure  # 0 is an error, not "default"
        return SensorModel(full_well=s.full_well, exposure=exposure,
                           read_noise=s.read_noise, bits=s.bits, gain=s.gain)
    except ValueError as e:
        raise SettingsError(str(e)) from None


def check_config(root: Path, config: dict) -> None:
    """First run writes polsynth.json; later runs (resume, shards, a suite's returned units) must use the
    same settings."""
    path = root / CONFIG_FILE
    if path.is_file():
        try:
            old = json.loads(path.read_text())
        except json.JSONDecodeError:
            raise RenderError(f"{path} is corrupt; remove it or use a new output folder") from None
        diff = [k for k in _PINNED if old.get(k) != config.get(k)]
        if diff:
            raise RenderError(f"{root} holds a render with other settings ({', '.join(diff)}); "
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
            out[v] = file_sha256(p)
    return dict(sorted(out.items()))


def _view_seed(seed: int, i: int) -> int:
    return (seed * 1000003 + i * 7919 + 1) % (1 << 32)


def _quiet(line: str) -> None:
    pass


def render_dataset(scene: str | Path, out: str | Path, settings: RenderSettings | None = None, *,
                   log: Callable[[str], None] | None = None, progress: bool = False) -> RenderResult:
    """Render `scene` (a Mitsuba 3 scene XML) into the dataset folder `out` with `settings` (defaults:
    RenderSettings()). Every setting is checked before anything is written. `log` gets the status lines
    (without a program prefix; warnings start with 'warning: '), `progress` shows a progress bar on stderr.
    Raises RenderError (SettingsError, SceneError, ...; the module docstring lists them)."""
    from .scene import load_scene, variant_problem

    s = RenderSettings() if settings is None else settings
    log = log or _quiet
    for name, v, lo in (("--spp", s.spp, 1), ("--max-depth", s.max_depth, 1), ("--seed", s.seed, 0)):
        if v < lo:  # every option before anything is written (a bad seed used to fail after view 0)
            raise SettingsError(f"{name} must be at least {lo}, got {v}")
    if s.max_depth > MAX_DEPTH:
        raise SettingsError(f"--max-depth must be at most {MAX_DEPTH} (Mitsuba's 32-bit integer), got {s.max_depth}")
    why = variant_problem(s.variant)
    if why:
        raise SettingsError(f"--variant {why}")
    for name, v in (("--width", s.width), ("--height", s.height)):
        if v is not None and v < 2:
            raise SettingsError(f"{name} must be at least 2")
    if s.layout not in ("polgs", "nersp", "pandora"):
        raise SettingsError(f"--layout must be polgs, nersp or pandora, got {s.layout!r}")
    model = _sensor_model(s)
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise RenderError(f"output path {out} exists and is not a folder")
    if out.is_dir() and not (out / CONFIG_FILE).is_file() and _has_content(out):
        raise RenderError(f"{out} is not empty and holds no {CONFIG_FILE}, so it is not a polsynth render to resume; "
                          "use a new output folder")
    scene_path = Path(scene)
    t0 = time.time()
    loaded = load_scene(scene_path, s.variant)
    import mitsuba as mi

    mi.set_log_level(mi.LogLevel.Error)
    plan = _plan_cameras(s, loaded)
    from polgs.limits import check, render_needs

    try:
        check(render_needs(plan.cameras[0].width, plan.cameras[0].height, s.spp))  # before anything is written
    except UsageError as e:
        raise SettingsError(str(e)) from None
    n = len(plan.cameras)
    a, b = (0, n) if s.views_range is None else s.views_range
    if not (0 <= a < b <= n):
        raise SettingsError(f"--views-range {a}:{b} is outside 0:{n}")
    W, H = plan.cameras[0].width, plan.cameras[0].height
    cam_hash = hashlib.sha256(np.concatenate([camera_key(c) for c in plan.cameras]).tobytes()).hexdigest()
    config = {
        "scene": str(loaded.path), "scene_sha256": hashlib.sha256(loaded.path.read_bytes()).hexdigest(),
        "scene_files_sha256": scene_files_sha256(loaded),
        "variant": s.variant, "width": W, "height": H, "spp": s.spp, "seed": s.seed,
        "max_depth": s.max_depth, "split": bool(s.split), "camera": s.camera,
        "sensor_model": model.to_json() if model else None, "mosaic": bool(s.mosaic),
        "n_views": n, "camera_source": plan.source,
        "elevation": _elevation_text(s) if plan.source == "orbit" else None,
        "fov": s.fov if plan.source == "orbit" else None, "cameras_sha256": cam_hash,
    }
    if model:
        config["camera"] = {"type": "sensor", **model.to_json()}
    from polgs.folderlock import held

    with held(out, "polsynth", span=(a, b), what="dataset folder"):  # shards of other views may run beside
        return _render_locked(s, loaded, plan, config, model, out, a, b, t0, log, progress)


def _render_locked(s: RenderSettings, loaded, plan, config: dict, model, out: Path, a: int, b: int, t0: float,
                   log, progress: bool) -> RenderResult:
    n, W, H = len(plan.cameras), plan.cameras[0].width, plan.cameras[0].height
    writer = DatasetWriter(out, colors=("Y",) if "mono" in s.variant else ("R", "G", "B"))
    check_config(out, config)
    names = [f"{i:04d}" for i in range(n)]
    todo = [i for i in range(a, b) if not writer.is_done(names[i])]
    skipped = (b - a) - len(todo)
    log(f"{loaded.path.name}: {n} views ({plan.source}), {W}x{H}, {s.spp} spp, {s.variant}; "
        f"rendering {len(todo)} of views {a}:{b}" + (f" ({skipped} already done)" if skipped else ""))
    for w in loaded.warnings:
        log(f"warning: {w}")
    if todo:
        _render_views(s, loaded, plan, names, todo, writer, model, log, progress)
    done = sum(writer.is_done(nm) for nm in names)
    if done < n:
        log(f"{n - done} of {n} views remain; run the other shards (or without --views-range) to finish {out}")
        return RenderResult(out, n, done, len(todo), None)
    ds = _finalize(s, loaded, plan, names, writer, model, config, log)
    log(f"dataset complete: {out} ({n} views, {time.time() - t0:.1f} s)")
    return RenderResult(out, n, done, len(todo), ds)


def _render_views(s: RenderSettings, loaded, plan, names, todo, writer, model, log, progress: bool) -> None:
    from tqdm import tqdm

    from .preview import previews
    from .render import ViewRenderer
    from .sensor import ANGLES, mosaic, simulate

    cams = plan.cameras
    renderer = ViewRenderer(loaded, cams[0].width, cams[0].height, s.spp, s.max_depth, s.split)
    colors = renderer.colors
    for i in tqdm(todo, desc="polsynth", unit="view", file=sys.stderr, dynamic_ncols=True, disable=not progress):
        v = renderer.render(cams[i], _view_seed(s.seed, i))
        if v.nonfinite:
            log(f"warning: view {names[i]}: {v.nonfinite} NaN/inf Stokes values set to 0")
        extras, pngs = {}, {}
        for kind, sp in v.split.items():
            extras[kind] = {f"S{k}.{c}": sp[k, ..., j] for k in range(4) for j, c in enumerate(colors)}
        stokes = v.stokes
        if model is not None:
            rng = np.random.default_rng([s.seed, i, 0x5E5])
            dn, stokes = simulate(v.stokes, model, rng)
            extras["polarizer"] = {f"I{a}.{c}": dn[a][..., j].astype(np.float32)
                                   for a in ANGLES for j, c in enumerate(colors)}
            extras["stokes_ideal"] = {f"S{k}.{c}": v.stokes[k, ..., j] for k in range(4) for j, c in enumerate(colors)}
            if s.mosaic:
                raw = mosaic(dn)
                pngs["mosaic"] = raw.astype(np.uint8 if model.bits <= 8 else np.uint16)
        writer.write_view(names[i], cams[i], stokes, v.mask, v.normal, v.depth, extras=extras,
                          previews=previews(stokes, v.mask), pngs=pngs)


def _finalize(s: RenderSettings, loaded, plan, names, writer, model, config, log) -> Dataset:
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
                      "drjit": dr.__version__, "variant": s.variant,
                      "integrator": f"stokes(path, max_depth={s.max_depth}), box pixel filter",
                      "command": "polsynth " + " ".join(sys.argv[1:]) if sys.argv and "polsynth" in sys.argv[0] else None},
        "scene": {"file": str(loaded.path), "sha256": config["scene_sha256"]},
        "seed": s.seed, "spp": s.spp, "max_depth": s.max_depth,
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
        "split": None if not s.split else {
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
    if s.layout != "polgs":  # also export for the official tools (polgs.interop)
        from polgs.interop import write_nersp, write_pandora

        exported = root / s.layout
        (write_nersp if s.layout == "nersp" else write_pandora)(ds, exported)
        log(f"exported the dataset in {s.layout}'s layout to {exported}")
    return ds

