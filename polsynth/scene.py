"""Loading a scene XML for polsynth: clear errors, procedural assets, sensors, materials, GT mesh/env.

Every failure a user can cause (missing or malformed XML, unknown plugin, missing mesh, no shapes,
wrong variant) raises `SceneError` with a one-line message; the CLI prints it and exits non-zero.
"""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from polgs.commandline import one_line

from . import RenderError, assets

# BSDFs whose polarization Mitsuba keeps (docs/conventions.md, "Mitsuba notes"); others are rendered but flagged.
POLARIZING_BSDFS = {"pplastic", "conductor", "roughconductor", "dielectric", "measured_polarized",
                    "polarizer", "retarder", "circular"}
_WRAPPERS = {"twosided", "mask", "bumpmap", "normalmap", "blendbsdf"}
_PLASTICS = {"pplastic", "plastic", "roughplastic"}
_SPECULAR_ONLY = {"conductor", "roughconductor", "dielectric", "roughdielectric", "thindielectric"}


class SceneError(RenderError):
    """A scene cannot be used; the message is one line that says why."""


def _mitsuba_line(e) -> str:
    """A (Mitsuba) error message as one line of at most 400 characters."""
    return one_line(e, limit=400)


def _mitsuba():
    try:
        import mitsuba as mi
    except ImportError:
        raise SceneError("mitsuba is not installed (pip install mitsuba==3.9.1)") from None
    return mi


def variant_problem(variant: str) -> str | None:
    """Why `variant` cannot render a polsynth dataset (unknown to this Mitsuba, not polarized, or scalar), else None."""
    mi = _mitsuba()
    # polsynth traces its rays as arrays (one lane per pixel): a JIT variant (llvm_*, cuda_*), not a scalar one
    usable = [v for v in mi.variants() if "polarized" in v and not v.startswith("scalar_")]
    if variant not in mi.variants():
        return f"{variant!r} is not a variant of this Mitsuba build; its polarized ones: {', '.join(usable)}"
    if "polarized" not in variant:
        return f"{variant!r} is not polarized; polsynth needs one of {', '.join(usable)}"
    if variant.startswith("scalar_"):
        return f"{variant!r} is a scalar variant; polsynth renders with a JIT one: {', '.join(usable)}"
    return None


def set_variant(variant: str):
    """Import mitsuba and select a polarized variant; returns the mitsuba module."""
    mi = _mitsuba()
    why = variant_problem(variant)
    if why:
        raise SceneError(f"variant {why}")
    try:
        mi.set_variant(variant)
    except Exception as e:  # cuda without a GPU, missing LLVM
        raise SceneError(f"cannot use variant {variant}: {_mitsuba_line(e)}") from None
    return mi


@dataclass
class XmlSensor:
    """A perspective sensor read from the XML (Mitsuba's own parameters)."""

    to_world: np.ndarray  # [4, 4] Mitsuba camera (+x left, +y up, +z forward) to world
    x_fov: float  # degrees
    ppx: float
    ppy: float
    width: int
    height: int


@dataclass
class LoadedScene:
    path: Path
    variant: str
    scene: object  # mi.Scene
    tree: ET.ElementTree
    sensors: list[XmlSensor]
    bbox: tuple[np.ndarray, np.ndarray]
    materials: list[dict]
    ior: float | None
    emitter: dict | None  # {'type': 'envmap'|'constant', ...}
    warnings: list[str] = field(default_factory=list)


def _parse_xml(path: Path) -> ET.ElementTree:
    if not path.exists():
        raise SceneError(f"scene file not found: {path}")
    if not path.is_file():
        raise SceneError(f"scene path is not a file: {path}")
    try:
        tree = ET.parse(path)
    except ET.ParseError as e:
        raise SceneError(f"malformed scene XML {path}: {e}") from None
    if tree.getroot().tag != "scene":
        raise SceneError(f"{path}: root element is <{tree.getroot().tag}>, expected <scene>")
    return tree


def _ensure_assets(tree: ET.ElementTree, folder: Path) -> list[str]:
    """Generate missing files the XML references that a recipe in `assets` knows how to make."""
    made = []
    for el in tree.getroot().iter("string"):
        if el.get("name") != "filename" or not el.get("value") or "$" in el.get("value"):
            continue
        p = Path(el.get("value"))
        p = p if p.is_absolute() else folder / p
        if not p.exists() and assets.has_recipe(p.name):
            try:
                assets.make(p)
            except FileNotFoundError as e:  # (a subclass of OSError: caught first)
                raise SceneError(_mitsuba_line(e)) from None
            except OSError as e:
                raise SceneError(f"cannot write the generated asset {p}: {e.strerror or e}") from None
            made.append(str(p))
    return made


def load_scene(path: str | Path, variant: str) -> LoadedScene:
    """Parse, check and load a scene XML (meshes resolve relative to the XML's folder)."""
    path = Path(path).resolve() if Path(path).exists() else Path(path)
    tree = _parse_xml(path)
    mi = set_variant(variant)
    _ensure_assets(tree, path.parent)
    try:
        scene = mi.load_file(str(path))
    except Exception as e:
        raise SceneError(f"Mitsuba cannot load {path.name}: {_mitsuba_line(e)}") from None
    shapes = scene.shapes()
    if not shapes:
        raise SceneError(f"{path} has no shapes to render")
    bb = scene.bbox()
    lo, hi = np.array(bb.min, float).ravel(), np.array(bb.max, float).ravel()
    if not (np.isfinite(lo).all() and np.isfinite(hi).all()) or (hi < lo).any():
        raise SceneError(f"{path}: the shapes have no finite bounding box")
    warnings: list[str] = []
    sensors = [_read_sensor(s, path) for s in scene.sensors()]
    materials, ior = _materials(mi, scene, tree, warnings)
    emitter = _emitter_info(mi, scene, tree, path.parent, warnings)
    return LoadedScene(path, variant, scene, tree, sensors, (lo, hi), materials, ior, emitter, warnings)


def _read_sensor(sensor, path: Path) -> XmlSensor:
    import mitsuba as mi

    if sensor.class_name() != "PerspectiveCamera":
        raise SceneError(f"{path}: only perspective sensors are supported, found {sensor.class_name()}")
    p = mi.traverse(sensor)
    to_world = np.array(p["to_world"].matrix, dtype=np.float64).reshape(4, 4)
    size = np.array(p["film.size"]).ravel()
    crop = np.array(p["film.crop_size"]).ravel()
    if (crop != size).any():
        raise SceneError(f"{path}: sensors with a film crop window are not supported")
    return XmlSensor(to_world, float(np.array(p["x_fov"]).ravel()[0]),
                     float(np.array(p["principal_point_offset_x"]).ravel()[0]),
                     float(np.array(p["principal_point_offset_y"]).ravel()[0]), int(size[0]), int(size[1]))


def _scalar(v):
    """A JSON-friendly float or short list for a Mitsuba parameter value; None if not numeric/small."""
    try:
        a = np.array(v, dtype=np.float64).ravel()
    except (TypeError, ValueError):
        return None
    return float(a[0]) if a.size == 1 else a.tolist() if 1 < a.size <= 8 else None


def _xml_properties(el: ET.Element) -> dict:
    """The literal properties of a <bsdf> element (name -> value text, or the nested plugin type)."""
    props = {}
    for c in el:
        if c.get("name") is None:
            continue
        props[c.get("name")] = c.get("value") if c.get("value") is not None else {"type": c.get("type"), "tag": c.tag}
    return props


def _materials(mi, scene, tree, warnings) -> tuple[list[dict], float | None]:
    out, ior, seen = [], None, set()
    for el in tree.getroot().iter("bsdf"):
        t = el.get("type", "?")
        if t not in POLARIZING_BSDFS and t not in _WRAPPERS:
            warnings.append(f"bsdf {t!r} depolarizes in Mitsuba; its light is unpolarized")
    for s in scene.shapes():
        b = s.bsdf()
        if b is None or id(b) in seen:
            continue
        seen.add(id(b))
        params = {}
        for k, v in mi.traverse(b).items():
            if any(t in k for t in ("eta", "k.value", "alpha")):  # colour values are spectral coefficients
                val = _scalar(v)
                if val is not None:
                    params[k] = val
        xml = [el for el in tree.getroot().iter("bsdf") if b.id() and el.get("id") == b.id()]
        rec = {"shape": s.id(), "bsdf": b.class_name(), "id": b.id(), "params": params}
        if xml:
            rec["xml"] = {"type": xml[0].get("type"), **_xml_properties(xml[0])}
        out.append(rec)
        if ior is None and "Conductor" not in b.class_name():  # a conductor's eta is not the dataset's ior
            for k, v in params.items():
                if k.endswith("eta.value") and isinstance(v, float):
                    ior = v
    return out, ior


def _emitter_info(mi, scene, tree, folder: Path, warnings) -> dict | None:
    ems = [e for e in tree.getroot().findall("emitter")]
    infinite = [e for e in ems if e.get("type") in ("envmap", "constant")]
    if len(ems) != len(infinite):
        warnings.append("scene has emitters other than envmap/constant; the GT envmap covers only those")
    if not infinite:
        if not ems:
            warnings.append("scene has no emitter: the environment is black")
            return {"type": "none"}
        return None
    if len(infinite) > 1:
        warnings.append("several environment emitters; the GT envmap is the first one only")
    el = infinite[0]
    mi_em = [e for e in scene.emitters() if e.class_name() in ("EnvironmentMapEmitter", "ConstantBackgroundEmitter")]
    if el.get("type") == "constant":
        rad = [1.0, 1.0, 1.0]
        for c in el:
            if c.get("name") == "radiance":
                if c.tag == "float":
                    rad = [float(c.get("value"))] * 3
                elif c.tag == "rgb":
                    vals = [float(x) for x in re.split(r"[,\s]+", c.get("value").strip())]
                    rad = vals * 3 if len(vals) == 1 else vals
                else:
                    warnings.append("constant emitter radiance is not a float/rgb; GT envmap assumes 1")
        return {"type": "constant", "radiance": rad}
    fname = None
    for c in el:
        if c.tag == "string" and c.get("name") == "filename":
            fname = c.get("value")
    p = mi.traverse(mi_em[0]) if mi_em else {}
    to_world = np.array(p["to_world"].matrix, dtype=np.float64).reshape(4, 4) if "to_world" in p else np.eye(4)
    scale = float(np.array(p["scale"]).ravel()[0]) if "scale" in p else 1.0
    fpath = Path(fname) if fname else None
    if fpath is not None and not fpath.is_absolute():
        fpath = folder / fpath
    return {"type": "envmap", "filename": str(fpath), "scale": scale, "to_world": to_world}


# --- the diffuse / specular split -------------------------------------------------------------

def _set_float(el: ET.Element, name: str, value: float) -> None:
    for c in list(el):
        if c.get("name") == name:
            el.remove(c)
    ET.SubElement(el, "float", {"name": name, "value": repr(value)})


def split_tree(tree: ET.ElementTree, part: str) -> tuple[ET.ElementTree, list[str]]:
    """A copy of the scene whose BSDFs keep only their `part` ('diffuse' or 'specular') lobe.

    pplastic/plastic: the other reflectance is set to 0; conductors and dielectrics are all specular;
    `diffuse` is all diffuse. Returns the tree and the BSDF types it could not split.
    """
    assert part in ("diffuse", "specular")
    root = ET.fromstring(ET.tostring(tree.getroot()))
    unsplit = []
    for el in root.iter("bsdf"):
        t = el.get("type")
        if t in _PLASTICS:
            _set_float(el, "specular_reflectance" if part == "diffuse" else "diffuse_reflectance", 0.0)
        elif t in _SPECULAR_ONLY:
            if part == "diffuse":
                _set_float(el, "specular_reflectance", 0.0)
                if "dielectric" in t:
                    _set_float(el, "specular_transmittance", 0.0)
        elif t == "diffuse":
            if part == "specular":
                _set_float(el, "reflectance", 0.0)
        elif t not in _WRAPPERS:
            unsplit.append(t)
    for s in list(root.findall("sensor")) + list(root.findall("integrator")):
        root.remove(s)
    return ET.ElementTree(root), sorted(set(unsplit))


def load_split_scene(loaded: LoadedScene, part: str):
    """Load the `part`-only copy of the scene (same assets, resolved from the XML's folder)."""
    import mitsuba as mi

    tree, unsplit = split_tree(loaded.tree, part)
    if unsplit:
        loaded.warnings.append(f"--split: bsdfs {unsplit} were not split (kept in both parts)")
    resolver = mi.file_resolver()
    folder = str(loaded.path.parent)
    resolver.prepend(folder)
    try:
        return mi.load_string(ET.tostring(tree.getroot(), encoding="unicode"))
    except Exception as e:
        raise SceneError(f"cannot load the {part}-only scene for --split: {_mitsuba_line(e)}") from None


# --- ground truth geometry and environment ----------------------------------------------------

def _transform_points(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    return p @ T[:3, :3].T + T[:3, 3]


def gt_mesh(loaded: LoadedScene) -> tuple[np.ndarray, np.ndarray]:
    """All scene shapes merged into one world-space triangle mesh (vertices [V,3], faces [F,3]).

    Meshes are taken as Mitsuba holds them (already in world space); analytic spheres, rectangles
    and disks are tessellated (spheres: icosphere, 5 subdivisions, ~0.1% radius error).
    """
    import mitsuba as mi
    import trimesh

    verts, faces, n = [], [], 0
    for s in loaded.scene.shapes():
        cls = s.class_name()
        if s.is_mesh():
            p = mi.traverse(s)
            v = np.array(p["vertex_positions"], np.float64).reshape(-1, 3)
            f = np.array(p["faces"], np.int64).reshape(-1, 3)
        else:
            T = np.array(mi.traverse(s)["to_world"].matrix, np.float64).reshape(4, 4)
            if cls == "Sphere":
                ico = trimesh.creation.icosphere(subdivisions=5)
                v, f = _transform_points(T, np.asarray(ico.vertices)), np.asarray(ico.faces)
            elif cls == "Rectangle":
                v = _transform_points(T, np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], float))
                f = np.array([[0, 1, 2], [0, 2, 3]])
            elif cls == "Disk":
                a = np.linspace(0, 2 * np.pi, 129)[:-1]
                ring = np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], 1)
                v = _transform_points(T, np.concatenate([[[0, 0, 0]], ring]))
                f = np.stack([np.zeros(128, int), 1 + np.arange(128), 1 + (np.arange(128) + 1) % 128], 1)
            else:
                loaded.warnings.append(f"GT mesh: shape {s.id() or cls} ({cls}) is not tessellated; left out")
                continue
        verts.append(v)
        faces.append(f + n)
        n += len(v)
    if not verts:
        raise SceneError("no shape could be turned into a GT mesh")
    return np.concatenate(verts), np.concatenate(faces)


def gt_envmap(loaded: LoadedScene, width: int = 512) -> np.ndarray | None:
    """The GT environment map in the dataset's world lat-long convention (polgs.latlong), [W/2, W, 3].

    For an `envmap` emitter, each pixel is Mitsuba's own lookup (bilinear, scale applied) in that
    pixel's world direction, so it is exactly what the renderer saw there (up to the spectral
    upsampling of its RGB); a `constant` emitter gives a constant map. None for other emitters.
    """
    from polgs.latlong import latlong_directions, mitsuba_latlong_lookup

    e = loaded.emitter
    if e is None:
        return None
    H = width // 2
    if e["type"] == "none":
        return np.zeros((H, width, 3), np.float32)
    if e["type"] == "constant":
        return np.broadcast_to(np.asarray(e["radiance"], np.float32), (H, width, 3)).copy()
    img = read_image_linear(e["filename"])
    d_world = latlong_directions(height=H, width=width)
    return (e["scale"] * mitsuba_latlong_lookup(img, d_world, to_world=e["to_world"])).astype(np.float32)


def read_image_linear(path: str | Path) -> np.ndarray:
    """A linear float RGB image [H, W, 3] via Mitsuba's Bitmap (EXR, HDR, PNG with sRGB decoding)."""
    import mitsuba as mi

    try:
        bmp = mi.Bitmap(str(path))
    except Exception as e:
        raise SceneError(f"cannot read image {path}: {_mitsuba_line(e)}") from None
    bmp = bmp.convert(mi.Bitmap.PixelFormat.RGB, mi.Struct.Type.Float32, srgb_gamma=False)
    return np.array(bmp, np.float32)
