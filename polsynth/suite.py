"""`polsynth suite SUITE.toml -o OUT/`: a benchmark suite expanded into datasets and rendered in work units.

docs/suites.md is the spec (suite file, manifest.json, executors). In short: the suite names scenes
(XML files, or built-in procedural families with seeds), materials, environments, the orbit rig and the
render settings, and a `cross` or `list` combination rule. Expansion is deterministic: one entry per
combination, named `<scene>__<material>__<environment>`, with its own scene XML under OUT/_scenes/
(every file it references copied or generated next to it) and a seed derived from the suite seed and
the entry's name. A work unit is (entry, view range), rendered by `polsynth.pipeline.render_dataset` with
that views_range (what `polsynth render --views-range` runs), so resume, shards and finalize are the
render's own; a killed suite resumes where it stopped.
"""

from __future__ import annotations

import hashlib
import json
import re
import shutil
import sys
import tempfile
import tomllib
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from polgs.atomic import cannot_write
from polgs.commandline import one_line
from polgs.dataset import DatasetError
from polgs.folderlock import LockError
from polgs.manifest import MANIFEST, MANIFEST_FORMAT, MANIFEST_VERSION, read_manifest
from polgs.names import NAME_MAX, safe_name

from . import RenderError
from .pipeline import (CONFIG_FILE, ORBIT_SIZE, ORBIT_VIEWS, RenderSettings, check_config, parse_range,
                       render_dataset)

FAILURES = "failures.json"
SCENES_DIR = "_scenes"
LOGS_DIR = "_logs"
FAMILIES = ("blob", "knot", "vase")
MATERIAL_TYPES = ("pplastic", "roughplastic", "conductor", "roughconductor")
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9.-]*$")
_D = RenderSettings()  # the suite's [render] and [rig] defaults are polsynth render's (an orbit rig)
_RENDER_KEYS = {"width": ORBIT_SIZE, "height": ORBIT_SIZE, "spp": _D.spp, "max_depth": _D.max_depth,
                "variant": _D.variant, "split": _D.split}
_RIG_KEYS = {"views": ORBIT_VIEWS, "elevation": list(parse_range(_D.elevation, "--elevation")), "fov": _D.fov}


class SuiteError(RuntimeError):
    """A suite file or output folder cannot be used; the message is one line that names it."""


@dataclass
class Entry:
    name: str
    seed: int
    scene: dict  # resolved scene item
    material: dict | None
    environment: dict | None
    render: dict
    rig: dict
    xml: str  # scene XML, relative to OUT/_scenes
    files: list[str]  # files the XML references, relative to OUT/_scenes
    scene_sha256: str

    @property
    def n_views(self) -> int:
        return int(self.rig["views"])

    def settings(self) -> dict:
        """What pins the entry's dataset (compared on a rerun into the same folder)."""
        return {"seed": self.seed, "scene": self.scene, "material": self.material, "environment": self.environment,
                "render": self.render, "rig": self.rig, "scene_sha256": self.scene_sha256}

    def render_settings(self, views_range: tuple[int, int] | None = None) -> RenderSettings:
        """The entry's render (views `views_range` of it: a work unit; None: all, which finalizes)."""
        r, g = self.render, self.rig
        return RenderSettings(views=g["views"], width=r["width"], height=r["height"], spp=r["spp"],
                              variant=r["variant"], seed=self.seed, max_depth=r["max_depth"],
                              elevation=(g["elevation"][0], g["elevation"][1]), fov=float(g["fov"]),
                              split=r["split"], views_range=views_range)

    def to_json(self) -> dict:
        return {"name": self.name, "dataset": self.name, **self.settings(), "xml": f"{SCENES_DIR}/{self.xml}",
                "files": [f"{SCENES_DIR}/{f}" for f in self.files], "n_views": self.n_views}


# --- reading the suite file --------------------------------------------------------------------

def _err(path: Path, msg: str) -> SuiteError:
    return SuiteError(f"{path}: {msg}")


def _table(path, d, key, kind=dict, default=None):
    v = d.get(key, default)
    if not isinstance(v, kind):
        raise _err(path, f"`{key}` must be a {'table' if kind is dict else 'list of tables' if kind is list else kind.__name__}")
    return v


def _name(path, item: dict, where: str, default: str | None = None) -> str:
    """A scene, material or environment name: letters, digits, '.' and '-' ('__' joins them into entry names)."""
    n = item.get("name", default)
    if not isinstance(n, str) or not _NAME.match(n):
        raise _err(path, f"{where}: name {n!r} must be letters, digits, '.' or '-' (and start with a letter or digit)")
    return safe_name(n, str(path), f"{where}: name", SuiteError)


def _derived_name(stem: str) -> str:
    """A name for an item named by a file's stem: its other characters as '-', leading '.'/'-' dropped."""
    return re.sub(r"[^A-Za-z0-9.-]", "-", stem).lstrip(".-")[:NAME_MAX] or "file"


def _settings(path, d: dict, key: str, defaults: dict) -> dict:
    t = _table(path, d, key, dict, {})
    unknown = set(t) - set(defaults)
    if unknown:
        raise _err(path, f"[{key}] has unknown keys {sorted(unknown)}; known: {sorted(defaults)}")
    out = {**defaults, **t}
    for k, v in out.items():
        want = type(defaults[k])
        ok = isinstance(v, (int, float)) and not isinstance(v, bool) if want is float else isinstance(v, want)
        if want is list:
            ok = isinstance(v, list) and len(v) == 2 and all(isinstance(x, (int, float)) for x in v)
        if want is int and isinstance(v, bool):
            ok = False
        if not ok:
            raise _err(path, f"[{key}] {k} = {v!r} is not a {want.__name__}" + (" of 2 numbers" if want is list else ""))
    for k in ("width", "height", "spp", "max_depth", "views"):
        if k in out and out[k] < (2 if k in ("width", "height") else 1):
            raise _err(path, f"[{key}] {k} = {out[k]} is too small")
    return out


def _scenes(path: Path, items: list) -> list[dict]:
    out = []
    for i, s in enumerate(items):
        where = f"scenes[{i}]"
        if not isinstance(s, dict):
            raise _err(path, f"{where} must be a table")
        if ("xml" in s) == ("family" in s):
            raise _err(path, f"{where} needs exactly one of `xml` (a scene file) or `family` ({', '.join(FAMILIES)})")
        if "xml" in s:
            xml = (path.parent / s["xml"]).resolve()
            if not xml.is_file():
                raise _err(path, f"{where}: scene file not found: {xml}")
            out.append({"name": _name(path, s, where, xml.stem), "xml": str(xml)})
            continue
        if s["family"] not in FAMILIES:
            raise _err(path, f"{where}: unknown family {s['family']!r}; built-in: {', '.join(FAMILIES)}")
        seeds = s.get("seeds", [0])
        if not (isinstance(seeds, list) and seeds and all(isinstance(x, int) and x >= 0 for x in seeds)):
            raise _err(path, f"{where}: seeds must be a list of integers >= 0")
        base = _name(path, s, where, s["family"])
        for sd in seeds:
            out.append({"name": base if "seeds" not in s else f"{base}-s{sd}", "family": s["family"], "seed": sd})
    return out


def _materials(path: Path, items: list) -> list[dict]:
    out = []
    for i, m in enumerate(items):
        where = f"materials[{i}]"
        if not isinstance(m, dict) or m.get("type") not in MATERIAL_TYPES:
            raise _err(path, f"{where}: type must be one of {', '.join(MATERIAL_TYPES)}")
        known = {"name", "type", "diffuse", "ior", "alpha", "metal", "eta", "k"}
        if set(m) - known:
            raise _err(path, f"{where}: unknown keys {sorted(set(m) - known)}")
        rec = {"name": _name(path, m, where, m["type"]), "type": m["type"]}
        if "plastic" in m["type"]:
            d = m.get("diffuse", [0.5, 0.5, 0.5])
            d = [float(d)] * 3 if isinstance(d, (int, float)) else d
            if not (isinstance(d, list) and len(d) == 3 and all(isinstance(x, (int, float)) for x in d)):
                raise _err(path, f"{where}: diffuse must be a number or 3 numbers")
            rec.update(diffuse=[float(x) for x in d], ior=float(m.get("ior", 1.5)), alpha=float(m.get("alpha", 0.1)))
        else:
            if "metal" in m and ("eta" in m or "k" in m):
                raise _err(path, f"{where}: give `metal` (a Mitsuba conductor name) or `eta` and `k`, not both")
            if "eta" in m:
                rec.update(eta=float(m["eta"]), k=float(m.get("k", 0.0)))
            else:
                rec["metal"] = str(m.get("metal", "Al"))
            if m["type"] == "roughconductor":
                rec["alpha"] = float(m.get("alpha", 0.1))
        out.append(rec)
    return out


def _environments(path: Path, items: list) -> list[dict]:
    out = []
    kinds = ("shipped", "procedural", "constant", "file", "folder")
    for i, e in enumerate(items):
        where = f"environments[{i}]"
        given = [k for k in kinds if k in (e if isinstance(e, dict) else {})]
        if len(given) != 1:
            raise _err(path, f"{where} needs exactly one of {', '.join(kinds)}")
        kind = given[0]
        scale = float(e.get("scale", 1.0))
        if kind == "folder":
            folder = (path.parent / e["folder"]).resolve()
            files = sorted(folder.glob("*.exr")) if folder.is_dir() else []
            if not files:
                raise _err(path, f"{where}: no *.exr files in {folder}")
            for f in files:
                n = _derived_name(f.stem)
                out.append({"name": n, "file": str(f), "scale": scale})
            continue
        if kind == "file":
            f = (path.parent / e["file"]).resolve()
            if not f.is_file():
                raise _err(path, f"{where}: environment map not found: {f}")
            out.append({"name": _name(path, e, where, _derived_name(f.stem)), "file": str(f),
                        "scale": scale})
        elif kind == "shipped":
            from .envmap import open3d_skybox_path

            try:
                open3d_skybox_path(str(e["shipped"]))
            except FileNotFoundError as ex:
                raise _err(path, f"{where}: {ex}") from None
            out.append({"name": _name(path, e, where, str(e["shipped"])), "shipped": str(e["shipped"]), "scale": scale})
        elif kind == "procedural":
            if e["procedural"] != "sky":
                raise _err(path, f"{where}: the procedural environment is 'sky'")
            out.append({"name": _name(path, e, where, "sky"), "procedural": "sky", "scale": scale})
        else:
            c = e["constant"]
            c = [float(c)] * 3 if isinstance(c, (int, float)) else c
            if not (isinstance(c, list) and len(c) == 3):
                raise _err(path, f"{where}: constant must be a number or 3 numbers")
            out.append({"name": _name(path, e, where, "constant"), "constant": [float(x) for x in c]})
    return out


def _unique(path, items, what):
    names = [x["name"] for x in items]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise _err(path, f"duplicate {what} names {dup}")
    return {x["name"]: x for x in items}


def _entry_seed(suite_seed: int, name: str) -> int:
    return int.from_bytes(hashlib.sha256(f"{suite_seed}/{name}".encode()).digest()[:4], "little") % (1 << 31)


def load_suite(path: str | Path) -> tuple[dict, list[dict]]:
    """Parse and check a suite file; returns its header and the list of (unrendered) entry specs."""
    path = Path(path)
    if not path.is_file():
        raise SuiteError(f"suite file not found: {path}")
    try:
        d = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise _err(path, f"not valid TOML: {e}") from None
    known = {"name", "seed", "combine", "views_per_unit", "render", "rig", "scenes", "materials", "environments",
             "entries"}
    if set(d) - known:
        raise _err(path, f"unknown keys {sorted(set(d) - known)}")
    render, rig = _settings(path, d, "render", _RENDER_KEYS), _settings(path, d, "rig", _RIG_KEYS)
    seed = d.get("seed", 0)
    vpu = d.get("views_per_unit", 12)
    for k, v in (("seed", seed), ("views_per_unit", vpu)):
        if not isinstance(v, int) or isinstance(v, bool) or v < (0 if k == "seed" else 1):
            raise _err(path, f"{k} must be an integer >= {0 if k == 'seed' else 1}")
    scenes = _unique(path, _scenes(path, _table(path, d, "scenes", list, [])), "scene")
    materials = _unique(path, _materials(path, _table(path, d, "materials", list, [])), "material")
    envs = _unique(path, _environments(path, _table(path, d, "environments", list, [])), "environment")
    if not scenes:
        raise _err(path, "names no scenes ([[scenes]])")
    combine = d.get("combine", "cross")
    if combine == "cross":
        combos = [(s, m, e) for s in scenes for m in (materials or [None]) for e in (envs or [None])]
    elif combine == "list":
        combos = []
        for i, c in enumerate(_table(path, d, "entries", list, [])):
            if not isinstance(c, dict) or "scene" not in c:
                raise _err(path, f"entries[{i}] needs a scene")
            for key, pool in (("scene", scenes), ("material", materials), ("environment", envs)):
                if key in c and c[key] not in pool:
                    raise _err(path, f"entries[{i}]: no {key} named {c[key]!r}")
            combos.append((c["scene"], c.get("material"), c.get("environment")))
        if not combos:
            raise _err(path, "combine = 'list' needs [[entries]]")
    else:
        raise _err(path, f"combine must be 'cross' or 'list', got {combine!r}")
    specs = []
    for s, m, e in combos:
        sc = scenes[s]
        if "family" in sc and (m is None or e is None):
            raise _err(path, f"scene {s!r} is procedural: every entry with it needs a material and an environment")
        name = safe_name("__".join(x for x in (s, m, e) if x), str(path), "entry name", SuiteError)
        specs.append({"name": name, "seed": _entry_seed(seed, name), "scene": sc,
                      "material": materials[m] if m else None, "environment": envs[e] if e else None,
                      "render": render, "rig": {**rig, "elevation": [float(x) for x in rig["elevation"]],
                                                "fov": float(rig["fov"])}})
    names = [x["name"] for x in specs]
    if len(set(names)) != len(names):
        raise _err(path, "two entries have the same scene, material and environment")
    header = {"name": d.get("name", path.stem), "seed": seed, "combine": combine, "views_per_unit": vpu}
    return header, specs


# --- writing each entry's scene ------------------------------------------------------------------

def _family_mesh(family: str, seed: int):
    """The family's base mesh (seed 0) or a smooth random deformation of it (seed > 0): anisotropic
    scale in [0.8, 1.2] and a displacement along the normals by three random plane waves (amplitude
    <= 4 % of the size). Returns vertices, faces, normals."""
    import trimesh

    from . import assets

    out = {"blob": assets.blob_mesh, "knot": assets.knot_mesh, "vase": assets.vase_mesh}[family]()
    V, F, N = (np.asarray(a, np.float64) for a in out[:3])
    if seed == 0:
        return V, F, N
    rng = np.random.default_rng([seed, 0xB10B])
    size = float(np.linalg.norm(V.max(0) - V.min(0)))
    disp = np.zeros(len(V))
    for _ in range(3):
        k = rng.normal(size=3)
        k *= rng.uniform(2.0, 6.0) / size / np.linalg.norm(k)
        disp += rng.uniform(0.005, 0.013) * size * np.sin(2 * np.pi * V @ k + rng.uniform(0, 2 * np.pi))
    V = (V + disp[:, None] * N) * rng.uniform(0.8, 1.2, size=3)
    m = trimesh.Trimesh(V, F, process=False)
    return np.asarray(m.vertices), np.asarray(m.faces), np.asarray(m.vertex_normals)


def _bsdf(mat: dict) -> ET.Element:
    el = ET.Element("bsdf", {"type": mat["type"], "id": "suite_material"})
    if "plastic" in mat["type"]:
        ET.SubElement(el, "rgb", {"name": "diffuse_reflectance", "value": ", ".join(repr(x) for x in mat["diffuse"])})
        ET.SubElement(el, "float", {"name": "int_ior", "value": repr(mat["ior"])})
        ET.SubElement(el, "float", {"name": "ext_ior", "value": "1.0"})
        ET.SubElement(el, "float", {"name": "alpha", "value": repr(mat["alpha"])})
    else:
        if mat.get("metal"):
            ET.SubElement(el, "string", {"name": "material", "value": mat["metal"]})
        else:
            ET.SubElement(el, "float", {"name": "eta", "value": repr(mat["eta"])})
            ET.SubElement(el, "float", {"name": "k", "value": repr(mat["k"])})
        if "alpha" in mat:
            ET.SubElement(el, "float", {"name": "alpha", "value": repr(mat["alpha"])})
    return el


def _emitter(env: dict, scenes_dir: Path) -> tuple[ET.Element, list[str]]:
    from . import assets

    if "constant" in env:
        el = ET.Element("emitter", {"type": "constant"})
        ET.SubElement(el, "rgb", {"name": "radiance", "value": ", ".join(repr(x) for x in env["constant"])})
        return el, []
    if "file" in env:
        rel = f"envmaps/{env['name']}.exr"
        dst = scenes_dir / rel
        if not dst.is_file() or dst.read_bytes() != Path(env["file"]).read_bytes():
            dst.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(env["file"], dst)
    else:
        rel = "envmaps/sky.exr" if "procedural" in env else f"envmaps/o3d_{env['shipped']}.exr"
        if not (scenes_dir / rel).is_file():
            (scenes_dir / rel).parent.mkdir(parents=True, exist_ok=True)
            assets.make(scenes_dir / rel)
    el = ET.Element("emitter", {"type": "envmap"})
    ET.SubElement(el, "string", {"name": "filename", "value": rel})
    ET.SubElement(el, "float", {"name": "scale", "value": repr(env["scale"])})
    t = ET.SubElement(el, "transform", {"name": "to_world"})
    ET.SubElement(t, "rotate", {"x": "1", "angle": "90"})  # lat-long EXRs are +y up (polsynth.assets)
    return el, [rel]


def _copy_path(ref: Path) -> str:
    """Where under _scenes/files/<scene>/ the copy of a file an XML references goes: an absolute reference by
    its name, a relative one by its path with '..' as '_up' (so the copy stays inside: polgs/names.py) and
    other characters as '-'."""
    parts = [ref.name] if ref.is_absolute() else [p for p in ref.parts if p != "."]
    return "/".join("_up" if p == ".." else re.sub(r"[^A-Za-z0-9_.+-]", "-", p).lstrip(".")[:NAME_MAX] or "_"
                    for p in parts)


def _xml_scene(sc: dict, scenes_dir: Path) -> tuple[ET.Element, list[str]]:
    """A user's scene XML with every file it references copied (or generated) under
    _scenes/files/<scene>/ and the references rewritten to those copies."""
    from . import assets
    from .scene import SceneError, _parse_xml

    src = Path(sc["xml"])
    try:
        root = _parse_xml(src).getroot()
    except SceneError as e:
        raise SuiteError(str(e)) from None
    files = []
    for el in root.iter("string"):
        v = el.get("value")
        if el.get("name") != "filename" or not v or "$" in v:
            continue
        p = Path(v) if Path(v).is_absolute() else src.parent / v
        rel = f"files/{sc['name']}/" + _copy_path(Path(v))
        dst = scenes_dir / rel
        dst.parent.mkdir(parents=True, exist_ok=True)
        if p.is_file():
            if not dst.is_file() or dst.read_bytes() != p.read_bytes():
                shutil.copyfile(p, dst)
        elif assets.has_recipe(p.name):
            if not dst.is_file():
                assets.make(dst)
        else:
            raise SuiteError(f"{src}: referenced file not found: {p}")
        el.set("value", rel)
        files.append(rel)
    return root, files


def _scene_root(spec: dict, scenes_dir: Path) -> tuple[ET.Element, list[str]]:
    from polgs.interop.outputs import write_mesh

    sc = spec["scene"]
    if "xml" in sc:
        root, files = _xml_scene(sc, scenes_dir)
    else:
        rel = f"meshes/{sc['family']}-s{sc['seed']}.ply"
        if not (scenes_dir / rel).is_file():
            V, F, N = _family_mesh(sc["family"], sc["seed"])
            write_mesh(scenes_dir / rel, V, F, normals=N)
        root = ET.Element("scene", {"version": "3.0.0"})
        sh = ET.SubElement(root, "shape", {"type": "ply", "id": "object"})
        ET.SubElement(sh, "string", {"name": "filename", "value": rel})
        files = [rel]
    if spec["material"] is not None:  # every BSDF of the scene is replaced by the suite's material
        bsdf_ids = {b.get("id") for b in root.iter("bsdf") if b.get("id")}
        for parent in list(root.iter()):
            for c in list(parent):
                if c.tag == "bsdf" or (c.tag == "ref" and c.get("id") in bsdf_ids and parent.tag == "shape"):
                    parent.remove(c)
        root.insert(0, _bsdf(spec["material"]))
        for sh in root.iter("shape"):
            ET.SubElement(sh, "ref", {"id": "suite_material"})
    if spec["environment"] is not None:  # the scene's environment emitters are replaced
        for c in list(root):
            if c.tag == "emitter" and c.get("type") in ("envmap", "constant"):
                root.remove(c)
        el, more = _emitter(spec["environment"], scenes_dir)
        root.append(el)
        files += more
    return root, files


def expand(suite_path: str | Path, out: str | Path) -> tuple[dict, list[Entry]]:
    """Load the suite, write every entry's scene under OUT/_scenes/ and check OUT's manifest.json
    (entries already there must have the same settings); writes the manifest; returns header, entries."""
    suite_path, out = Path(suite_path), Path(out)
    header, specs = load_suite(suite_path)
    if out.exists() and not out.is_dir():
        raise SuiteError(f"output path {out} exists and is not a folder")
    scenes_dir = out / SCENES_DIR
    try:
        scenes_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise cannot_write(SuiteError, "output folder", out, e) from None
    old = read_manifest(out, SuiteError) if (out / MANIFEST).is_file() else None
    entries = []
    for spec in specs:
        root, files = _scene_root(spec, scenes_dir)
        ET.indent(root)
        text = ET.tostring(root, encoding="unicode") + "\n"
        xml = f"{spec['name']}.xml"
        if not (scenes_dir / xml).is_file() or (scenes_dir / xml).read_text() != text:
            from polgs.atomic import write_atomic

            write_atomic(scenes_dir / xml, lambda tmp, text=text: tmp.write_text(text))
        sha = hashlib.sha256(text.encode()).hexdigest()
        entries.append(Entry(spec["name"], spec["seed"], spec["scene"], spec["material"], spec["environment"],
                             spec["render"], spec["rig"], xml, sorted(set(files)), sha))
    if old is not None:
        prev = {e["name"]: e for e in old["entries"]}
        for e in entries:
            p = prev.get(e.name)
            if p is None:
                continue
            diff = [k for k, v in json.loads(json.dumps(e.settings())).items() if p.get(k) != v]
            if diff:
                raise SuiteError(f"{out / MANIFEST}: entry {e.name} was expanded with other settings "
                                 f"({', '.join(diff)}); use the same suite or a new output folder")
    write_manifest(out, header, suite_path, entries)
    return header, entries


# --- the manifest ------------------------------------------------------------------------------------

def entry_status(out: Path, e: Entry) -> dict:
    """views_done (markers present) and status: done (dataset.json), partial, pending."""
    from polgs.dataset import View

    ds = Path(out) / e.name
    done = 0
    for i in range(e.n_views):
        p = ds / "views" / f"{i:04d}.json"
        try:
            View.from_json(json.loads(p.read_text()))
            done += 1
        except (OSError, json.JSONDecodeError, ValueError):
            pass
    status = "done" if (ds / "dataset.json").is_file() else "partial" if done else "pending"
    return {"status": status, "views_done": done}


def write_manifest(out: Path, header: dict, suite_path: Path, entries: list[Entry], failed: dict | None = None) -> None:
    from polgs.atomic import save_json_atomic

    rows = []
    for e in entries:
        st = entry_status(out, e)
        if failed and e.name in failed and st["status"] != "done":
            st["status"] = "failed"
        rows.append({**e.to_json(), **st})
    save_json_atomic(Path(out) / MANIFEST, {
        "format": MANIFEST_FORMAT, "version": MANIFEST_VERSION, **header, "suite": str(Path(suite_path).resolve()),
        "suite_sha256": hashlib.sha256(Path(suite_path).read_bytes()).hexdigest(),
        "entry_seeds": "seed of an entry = first 4 bytes (little-endian) of sha256('<suite seed>/<entry name>') mod 2^31",
        "entries": rows,
        "done": sum(r["status"] == "done" for r in rows), "total": len(rows),
    })


# --- work units ----------------------------------------------------------------------------------------

def _render(entry: Entry, xml: Path, out: Path, views_range: tuple[int, int] | None) -> str:
    """render_dataset of the entry into `out`; the status lines it logged, as `polsynth render` prints them."""
    lines = []
    render_dataset(xml, out, entry.render_settings(views_range), log=lambda s: lines.append(f"polsynth: {s}"))
    return "".join(ln + "\n" for ln in lines)


def render_unit(entry: dict, a: int, b: int, out: str | None, payload: dict | None) -> dict:
    """One work unit: views a..b-1 of an entry (entry = Entry.to_json()).

    In place (`out` given, a shared file system): render_dataset of views a..b-1 into OUT/<entry>.
    Else the scene files come in `payload` (through the object store), the views are rendered into a
    temporary folder and returned as {relative path: bytes} for the driver to write.
    """
    if out is not None:
        out = Path(out)
        log = _render(Entry(**_entry_fields(entry)), out / entry["xml"], out / entry["name"], (a, b))
        return {"log": log, "files": None}
    with tempfile.TemporaryDirectory(prefix="polsynth-unit-") as tmp:
        tmp = Path(tmp)
        from polgs.executor import unpack_files

        unpack_files(tmp / SCENES_DIR, payload)
        ds = tmp / "ds"
        log = _render(Entry(**_entry_fields(entry)), tmp / entry["xml"], ds, (a, b))
        names = [CONFIG_FILE]
        for i in range(a, b):
            rec = json.loads((ds / "views" / f"{i:04d}.json").read_text())
            names += list(rec["files"].values()) + [f"views/{i:04d}.json"]
        from polgs.executor import pack_files

        return {"log": log, "files": pack_files(ds, names)}


def _entry_fields(d: dict) -> dict:
    return {"name": d["name"], "seed": d["seed"], "scene": d["scene"], "material": d["material"],
            "environment": d["environment"], "render": d["render"], "rig": d["rig"],
            "xml": d["xml"], "files": d["files"], "scene_sha256": d["scene_sha256"]}


def _store_returned(out: Path, entry: Entry, files: dict) -> None:
    """Write a unit's returned files into OUT/<entry>: its polsynth.json must agree with the folder's
    (pipeline.check_config), the view markers go last."""
    from polgs.executor import unpack_files

    ds = out / entry.name
    (ds / "views").mkdir(parents=True, exist_ok=True)
    check_config(ds, json.loads(files.pop(CONFIG_FILE)))
    unpack_files(ds, files, last=lambda n: n.startswith("views/"))


def run_suite(suite_path, out, executor="local", workers=None, threads=None, address=None, shared_fs=False,
              retries=2, views_per_unit=None, progress=True, dry_run=False) -> int:
    from polgs.folderlock import held

    out = Path(out)
    load_suite(suite_path)  # a bad suite file is refused before OUT is created and locked
    with held(out, "polsynth suite", what="suite folder"):
        return _run_suite_locked(suite_path, out, executor, workers, threads, address, shared_fs, retries,
                                 views_per_unit, progress, dry_run)


def _run_suite_locked(suite_path, out: Path, executor, workers, threads, address, shared_fs, retries,
                      views_per_unit, progress, dry_run) -> int:
    from polgs.executor import ExecutorError, Unit, run_units

    header, entries = expand(suite_path, out)
    vpu = header["views_per_unit"] if views_per_unit is None else views_per_unit
    if vpu < 1:
        raise SuiteError("--views-per-unit must be at least 1")
    units, by_key = [], {}
    for e in entries:
        st = entry_status(out, e)
        if st["status"] == "done":
            continue
        for a in range(0, e.n_views, vpu):
            b = min(a + vpu, e.n_views)
            if all((out / e.name / "views" / f"{i:04d}.json").is_file() for i in range(a, b)):
                continue
            key = f"{e.name}[{a}:{b}]"
            by_key[key] = e
            units.append((key, e, a, b))
    total_views = sum(e.n_views for e in entries)
    todo_views = sum(b - a for _, _, a, b in units)
    print(f"polsynth suite: {header['name']}: {len(entries)} entries, {total_views} views; {len(units)} units "
          f"({todo_views} views) to render" + (f", {total_views - todo_views} views already done"
                                              if todo_views < total_views else "") + f"; executor {executor}",
          file=sys.stderr)
    if dry_run:
        for e in entries:
            print(f"  {e.name}  seed {e.seed}  {e.n_views} views  {e.render['width']}x{e.render['height']} "
                  f"{e.render['spp']} spp")
        return 0
    in_place = executor == "local" or shared_fs
    payloads = {}
    if not in_place:
        from polgs.executor import pack_files, ray_init

        ray = ray_init(address)
        for e in {id(e): e for _, e, _, _ in units}.values():
            payloads[e.name] = ray.put(pack_files(out / SCENES_DIR, [e.xml] + e.files))
    work = [Unit(key, render_unit, (e.to_json(), a, b, str(out) if in_place else None,
                                    None if in_place else payloads[e.name])) for key, e, a, b in units]
    (out / LOGS_DIR).mkdir(exist_ok=True)

    def on_result(unit, value):
        e = by_key[unit.key]
        if value["files"] is not None:
            _store_returned(out, e, dict(value["files"]))
        (out / LOGS_DIR / f"{unit.key}.log").write_text(value["log"])

    try:
        outcomes = run_units(work, executor, workers=workers, threads=threads, retries=retries, address=address,
                             on_result=on_result, desc="polsynth suite", progress=progress)
    except ExecutorError as e:
        raise SuiteError(str(e)) from None
    failed = {}
    for o in outcomes:
        if not o.ok:
            failed.setdefault(by_key[o.key].name, []).append(o)
    # finalize on the driver every entry whose views are all done (dataset.json, mesh, envmap)
    for e in entries:
        st = entry_status(out, e)
        if st["status"] == "partial" and st["views_done"] == e.n_views:
            try:
                log = _render(e, out / SCENES_DIR / e.xml, out / e.name, None)
            except (RenderError, DatasetError, LockError, OSError) as ex:
                log = f"polsynth: error: {one_line(ex)}\n"
                failed.setdefault(e.name, [])
                print(f"polsynth suite: finalizing {e.name} failed: {one_line(ex)}", file=sys.stderr)
            (out / LOGS_DIR / f"{e.name}.finalize.log").write_text(log)
    write_manifest(out, header, Path(suite_path), entries, failed)
    report = [{"unit": o.key, "entry": by_key[o.key].name, "attempts": o.attempts, "errors": o.errors}
              for o in outcomes if not o.ok]
    from polgs.atomic import save_json_atomic

    if report:
        save_json_atomic(out / FAILURES, {"failed_units": report})
    elif (out / FAILURES).is_file():
        (out / FAILURES).unlink()
    done = sum(entry_status(out, e)["status"] == "done" for e in entries)
    if done < len(entries):
        raise SuiteError(f"{len(entries) - done} of {len(entries)} entries unfinished; {len(report)} unit(s) failed "
                         f"after {retries + 1} attempts (see {out / FAILURES}); rerun the same command to resume")
    print(f"polsynth suite: all {len(entries)} datasets complete in {out} (manifest: {out / MANIFEST})",
          file=sys.stderr)
    return 0
