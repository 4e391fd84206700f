"""The polgs dataset format, version 1: reader and writer (docs/dataset-format.md is the spec).

polsynth writes datasets only through `DatasetWriter`, and `polgs fit` reads them only through
`load_dataset`, so the format lives in one place. Every file is written atomically and a view counts
as finished only once its marker `views/<name>.json` exists, which is written last: a crash never
leaves a half-written view that a resumed run would take for done.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .camera import Camera
from .atomic import clean_stale_parts, read_json_object, save_json_atomic, save_png_atomic, writable_folder
from .commandline import one_line
from .digest import file_sha256
from .errors import DatasetError
from .exr import read_exr, stack_channels, write_exr
from .names import safe_name, safe_relpath

FORMAT_NAME = "polgs-dataset"
FORMAT_VERSION = 1

STOKES_FRAME = (
    "per-pixel camera frame of Mitsuba's stokes integrator: x = normalize(d x u), y = (-d) x x, with d the "
    "unit ray direction through the pixel centre and u the camera's up vector (-y of the OpenCV camera) in "
    "world coordinates; at the image centre x is image right and y image up. A linear polarizer at angle a, "
    "counter-clockwise from image right as displayed, transmits (s0 + s1 cos 2a + s2 sin 2a) / 2."
)

RGB = ("R", "G", "B")
MONO = ("Y",)


def stokes_channel_names(colors: tuple[str, ...]) -> list[str]:
    """EXR channel names S0.R .. S3.B (or S0.Y .. S3.Y for mono), Stokes-major."""
    return [f"S{k}.{c}" for k in range(4) for c in colors]


def _decode_png(path: Path, data: bytes) -> np.ndarray:
    """The PNG image in `data` (the bytes of `path`, named in messages)."""
    import io

    from PIL import Image

    try:
        with Image.open(io.BytesIO(data)) as im:
            return np.asarray(im)
    except Exception as e:  # truncated or garbage file: PIL raises OSError / SyntaxError / ValueError
        raise DatasetError(f"{path} is not a readable PNG image ({one_line(e)})") \
            from None


def _finite(a: np.ndarray, path: Path, what: str) -> np.ndarray:
    """`a` when every value is finite; DatasetError naming the file otherwise."""
    bad = int(np.size(a) - np.count_nonzero(np.isfinite(a)))
    if bad:
        raise DatasetError(f"{path}: {bad} ground-truth {what} values are NaN or inf")
    return a


@dataclass
class View:
    """One view of a dataset: its camera and the paths of its images (relative to the dataset root)."""

    name: str
    camera: Camera
    files: dict[str, str]  # kind -> relative path; kinds: stokes, mask, normal, depth, + optional extras

    def to_json(self) -> dict:
        return {
            "name": self.name,
            "K": self.camera.K.tolist(),
            "w2c": self.camera.w2c.tolist(),
            "width": self.camera.width,
            "height": self.camera.height,
            "files": dict(self.files),
        }

    @staticmethod
    def from_json(d: dict) -> "View":
        """A view from its JSON record; DatasetError naming the view and the field that is wrong."""
        if not isinstance(d, dict):
            raise DatasetError(f"a view record must be a JSON object, got {type(d).__name__}")
        name = safe_name(d.get("name", "?"), "view record", "view name", DatasetError)
        missing = [k for k in ("name", "K", "w2c", "width", "height", "files") if k not in d]
        if missing:
            raise DatasetError(f"view {name}: record lacks field{'s' if len(missing) > 1 else ''} "
                               f"{', '.join(map(repr, missing))}")

        def field_(key, conv, what):
            try:
                return conv(d[key])
            except (TypeError, ValueError):
                raise DatasetError(f"view {name}: field {key!r} must be {what}, got {d[key]!r:.60}") from None

        def integer(x):
            if isinstance(x, bool) or not isinstance(x, int):
                raise TypeError
            return x

        def matrix(n):
            return lambda x: np.array(x, dtype=np.float64).reshape(n, n)

        K = field_("K", matrix(3), "a 3x3 matrix of numbers")
        w2c = field_("w2c", matrix(4), "a 4x4 matrix of numbers")
        W = field_("width", integer, "an integer")
        H = field_("height", integer, "an integer")
        def obj(x):
            if not isinstance(x, dict):
                raise TypeError
            return dict(x)

        files = field_("files", obj, "an object")
        if not all(isinstance(k, str) and isinstance(v, str) for k, v in files.items()):
            raise DatasetError(f"view {name}: field 'files' must map kinds to relative paths (strings)")
        for k, rel in files.items():
            safe_relpath(rel, f"view {name}", f"files[{k!r}]", DatasetError)
        try:
            cam = Camera(K, w2c, W, H)
        except ValueError as e:
            raise DatasetError(f"view {name}: {e}") from None
        return View(name=str(d["name"]), camera=cam, files=files)


class MetaProperties:
    """Size, colours and index of refraction read from `meta`, shared by every dataset class."""

    meta: dict
    views: list

    @property
    def width(self) -> int:
        return int(self.meta["width"])

    @property
    def height(self) -> int:
        return int(self.meta["height"])

    @property
    def colors(self) -> tuple[str, ...]:
        return tuple(self.meta.get("colors", RGB))

    @property
    def ior(self) -> float:
        return float(self.meta.get("material", {}).get("ior", 1.5))

    def __len__(self) -> int:
        return len(self.views)


@dataclass
class Dataset(MetaProperties):
    """A dataset on disk: metadata plus lazy per-view image loaders.

    `sums` holds each view's recorded `files_sha256` (views/<name>.json); while `verify`, every file is
    hashed as it is read and refused when its size or SHA-256 differs (docs/dataset-format.md)."""

    root: Path
    meta: dict
    views: list[View]
    sums: dict[str, dict] = field(default_factory=dict)  # view name -> kind -> [size, sha256]
    verify: bool = False

    def _path(self, view: View, kind: str) -> Path:
        if kind not in view.files:
            raise DatasetError(f"view {view.name} has no {kind!r} image")
        return self.root / view.files[kind]

    def _read(self, view: View, kind: str, what: str = "image") -> tuple[Path, bytes]:
        """(path, bytes) of a view's file of `kind`, read once: the caller decodes the bytes, then `_check`s
        them (so a file that is no image at all gets the decoder's message, a valid but other one the hash's)."""
        path = self._path(view, kind)
        try:
            data = path.read_bytes()
        except (FileNotFoundError, IsADirectoryError):
            raise DatasetError(f"missing {what} {path}") from None
        return path, data

    def _check(self, view: View, kind: str, path: Path, data: bytes) -> None:
        """Refuse `data` (the bytes of `path`) when it is not the file recorded in the view's marker."""
        want = self.sums.get(view.name, {}).get(kind) if self.verify else None
        if want is None:
            return
        got = file_sha256(path, data)
        if len(data) != want[0] or got != want[1]:
            raise DatasetError(
                f"{path} is not the file recorded in views/{view.name}.json ({len(data)} bytes, SHA-256 "
                f"{got[:12]}..., recorded {want[0]} bytes, {str(want[1])[:12]}...): "
                "it was replaced or changed after the dataset was written (--no-verify reads it unchecked)")

    def _exr(self, view: View, kind: str, what: str) -> tuple[Path, dict]:
        path, data = self._read(view, kind, what)
        ch = read_exr(path, data)
        self._check(view, kind, path, data)
        return path, ch

    def _png(self, view: View, kind: str) -> np.ndarray:
        path, data = self._read(view, kind)
        img = _decode_png(path, data)
        self._check(view, kind, path, data)
        return img

    def stokes(self, i: int) -> np.ndarray:
        """Stokes image [4, H, W, C] (s0..s3, C colours) in the per-pixel camera frame."""
        v = self.views[i]
        path, ch = self._exr(v, "stokes", "Stokes image")
        try:
            s = stack_channels(ch, stokes_channel_names(self.colors), str(path))
        except KeyError as e:
            raise DatasetError(str(e).strip('"')) from None
        H, W = s.shape[:2]
        if (H, W) != (v.camera.height, v.camera.width):
            raise DatasetError(f"{path} is {W}x{H}, the camera says {v.camera.width}x{v.camera.height}")
        return s.reshape(H, W, 4, len(self.colors)).transpose(2, 0, 1, 3)

    def mask(self, i: int) -> np.ndarray:
        """Object mask, bool [H, W]."""
        v = self.views[i]
        m = self._png(v, "mask")
        if m.ndim == 3:
            m = m[..., -1] if m.shape[-1] in (2, 4) else m[..., 0]
        if m.shape != (v.camera.height, v.camera.width):
            raise DatasetError(
                f"mask of view {v.name} is {m.shape[1]}x{m.shape[0]}, the camera says "
                f"{v.camera.width}x{v.camera.height}"
            )
        return m > 127

    def normal(self, i: int) -> np.ndarray:
        """Ground-truth world-space unit normals [H, W, 3] (zero outside the mask)."""
        path, ch = self._exr(self.views[i], "normal", "normal image")
        try:
            n = stack_channels(ch, ["N.X", "N.Y", "N.Z"], str(path))
        except KeyError as e:
            raise DatasetError(str(e).strip('"')) from None
        return _finite(n, path, "normals")

    def depth(self, i: int) -> np.ndarray:
        """Ground-truth camera z-depth [H, W] (0 outside the mask)."""
        path, ch = self._exr(self.views[i], "depth", "depth image")
        if "Z" not in ch:
            raise DatasetError(f"{path} lacks channel 'Z' (has {sorted(ch)})")
        return _finite(ch["Z"], path, "depth")

    def split_stokes(self, i: int, part: str) -> np.ndarray | None:
        """Stokes [4, H, W, C] of the 'diffuse' or 'specular' part (`polsynth render --split`), None without."""
        v = self.views[i]
        if part not in v.files:
            return None
        path, ch = self._exr(v, part, f"{part} Stokes image")
        try:
            s = stack_channels(ch, stokes_channel_names(self.colors), str(path))
        except KeyError as e:
            raise DatasetError(str(e).strip('"')) from None
        return s.reshape(s.shape[0], s.shape[1], 4, len(self.colors)).transpose(2, 0, 1, 3)

    def image(self, i: int, kind: str) -> np.ndarray:
        """An extra image of a view by kind (e.g. 'diffuse', 'specular' Stokes; 'polarizer' I_a)."""
        _, ch = self._exr(self.views[i], kind, f"{kind} image")
        names = sorted(ch)
        return np.stack([ch[n] for n in names], -1)

    def png(self, i: int, kind: str) -> np.ndarray:
        """An extra PNG of a view by kind (e.g. 'mosaic': the raw polarizer mosaic, uint8 or uint16)."""
        img = self._png(self.views[i], kind)
        return img.astype(np.uint16) if img.dtype.kind in "iu" and img.max(initial=0) > 255 else img

    @property
    def mesh_path(self) -> Path | None:
        m = self.meta.get("mesh")
        return self.root / m if m else None

    @property
    def envmap_path(self) -> Path | None:
        e = self.meta.get("envmap")
        return self.root / e if e else None


def _check_meta(meta: dict, meta_path: Path, views: list[View]) -> None:
    """The metadata keys polgs uses (colors, material.ior, width/height, mesh, envmap): DatasetError naming
    the file and the key when one is malformed, instead of a silent default."""
    colors = meta.get("colors", list(RGB))
    if (not isinstance(colors, list) or not colors or not all(isinstance(c, str) and c for c in colors)
            or len(set(colors)) != len(colors)):
        raise DatasetError(f"{meta_path}: key 'colors' must be a list of distinct channel names such as "
                           f"{list(RGB)} or {list(MONO)}, got {colors!r:.60}")
    material = meta.get("material", {})
    if not isinstance(material, dict):
        raise DatasetError(f"{meta_path}: key 'material' must be an object (with 'ior'), got {material!r:.60}")
    if "ior" in material:
        from .config import ETA

        lo, hi = ETA.lo, ETA.hi  # the range of `polgs fit --eta`, which overrides it
        ior = material["ior"]
        if isinstance(ior, bool) or not isinstance(ior, (int, float)) or not (lo < ior <= hi):
            raise DatasetError(f"{meta_path}: key 'material.ior' must be a number in ({lo}, {hi}], got {ior!r:.60}")
    first = views[0].camera
    for key, got in (("width", first.width), ("height", first.height)):
        if key in meta and meta[key] != got:
            raise DatasetError(f"{meta_path}: key {key!r} is {meta[key]}, but the first view "
                               f"({views[0].name}) is {first.width}x{first.height}")
    for key in ("mesh", "envmap"):
        if meta.get(key) is not None:
            safe_relpath(meta[key], str(meta_path), f"key {key!r}", DatasetError)


def _recorded_sums(root: Path, views: list[View]) -> dict[str, dict]:
    """Each view's files_sha256 from its marker views/<name>.json (DatasetError naming the marker when it
    is missing, unreadable or lists other files than dataset.json; a marker of an older polgs without
    hashes leaves its view unchecked)."""
    sums = {}
    for v in views:
        path = root / "views" / f"{v.name}.json"
        if not path.is_file():
            raise DatasetError(f"{path} is missing: the recorded hashes of view {v.name} are gone "
                               "(--no-verify reads the dataset unchecked)")
        rec = read_json_object(path, DatasetError)
        got = rec.get("files_sha256")
        if got is None:
            continue
        if (not isinstance(got, dict) or rec.get("files") != v.files
                or not all(isinstance(w, list) and len(w) == 2 for w in got.values())):
            raise DatasetError(f"{path}: key 'files_sha256' does not describe the files dataset.json lists "
                               f"for view {v.name}")
        sums[v.name] = got
    return sums


def load_dataset(root: str | os.PathLike, verify: bool = True) -> Dataset:
    """Open a dataset folder; raises DatasetError with a clear message when it is not usable. With
    `verify` (default), every file is checked against the size and SHA-256 its view's marker recorded as
    it is read (`polgs fit/eval/convert --no-verify` turn it off)."""
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"no dataset folder at {root}")
    meta_path = root / "dataset.json"
    if not meta_path.is_file():
        markers = sorted((root / "views").glob("*.json")) if (root / "views").is_dir() else []
        if markers:
            raise DatasetError(
                f"{root} holds {len(markers)} finished views but no dataset.json: the render was "
                "interrupted or sharded; rerun `polsynth render` (it resumes) to finish it"
            )
        raise DatasetError(f"{root} is not a polgs dataset (no dataset.json)")
    meta = read_json_object(meta_path, DatasetError)
    if meta.get("format") != FORMAT_NAME:
        raise DatasetError(f"{meta_path}: format is {meta.get('format')!r}, expected {FORMAT_NAME!r}")
    version = meta.get("version", -1)
    if isinstance(version, bool) or not isinstance(version, int):
        raise DatasetError(f"{meta_path}: key 'version' must be an integer, got {version!r}")
    if version > FORMAT_VERSION:
        raise DatasetError(f"{meta_path}: format version {meta['version']} is newer than this polgs reads")
    for key in ("width", "height"):
        if key in meta and (isinstance(meta[key], bool) or not isinstance(meta[key], int) or meta[key] < 1):
            raise DatasetError(f"{meta_path}: key {key!r} must be a positive integer, got {meta[key]!r}")
    if not isinstance(meta.get("views", []), list):
        raise DatasetError(f"{meta_path}: key 'views' must be a list")
    try:
        views = [View.from_json(v) for v in meta.get("views", [])]
    except DatasetError as e:
        raise DatasetError(f"{meta_path}: {e}") from None
    if not views:
        raise DatasetError(f"{meta_path} lists no views")
    names = [v.name for v in views]
    if len(set(names)) != len(names):
        raise DatasetError(f"{meta_path}: view names repeat")
    _check_meta(meta, meta_path, views)
    sums = _recorded_sums(root, views) if verify else {}
    return Dataset(root=root, meta=meta, views=views, sums=sums, verify=verify)


@dataclass
class DatasetWriter:
    """Writes a dataset view by view; `finalize` writes dataset.json and cameras.npz from the markers."""

    root: Path
    colors: tuple[str, ...] = RGB
    _names: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.root = Path(self.root)
        writable_folder(self.root, DatasetError)
        (self.root / "views").mkdir(exist_ok=True)
        # debris of killed writes; an hour old, so a shard writing into the same folder keeps its own
        clean_stale_parts(self.root, min_age_s=3600)

    def marker(self, name: str) -> Path:
        return self.root / "views" / f"{safe_name(name, str(self.root), 'view name', DatasetError)}.json"

    def is_done(self, name: str) -> bool:
        """True when view `name` was completely written: its marker parses and every file it lists has the
        size and SHA-256 recorded in it (a file deleted, truncated or replaced since makes the view undone)."""
        p = self.marker(name)
        if not p.is_file():
            return False
        try:
            rec = json.loads(p.read_text())
            view = View.from_json(rec)
        except (json.JSONDecodeError, UnicodeDecodeError, DatasetError):
            return False
        sums = rec.get("files_sha256")
        if not isinstance(sums, dict):  # a marker of an older polgs: the files must at least exist
            return all((self.root / f).is_file() for f in view.files.values())
        for kind, rel in view.files.items():
            f = self.root / rel
            want = sums.get(kind)
            if not isinstance(want, list) or len(want) != 2 or not f.is_file() or f.stat().st_size != want[0]:
                return False
            if file_sha256(f) != want[1]:
                return False
        return True

    def write_view(
        self,
        name: str,
        camera: Camera,
        stokes: np.ndarray,  # [4, H, W, C]
        mask: np.ndarray,  # [H, W] bool
        normal: np.ndarray | None = None,  # [H, W, 3] world
        depth: np.ndarray | None = None,  # [H, W]
        extras: dict[str, dict[str, np.ndarray]] | None = None,  # kind -> EXR channels
        previews: dict[str, np.ndarray] | None = None,  # kind -> uint8 image
        pngs: dict[str, np.ndarray] | None = None,  # kind -> uint8 or uint16 [H, W] image (e.g. raw mosaic)
    ) -> View:
        """Write one view's images, then its marker (last, so an interrupted view is never 'done')."""
        where = str(self.root)
        safe_name(name, where, "view name", DatasetError)  # before any file is written
        for kind in [*(extras or {}), *(pngs or {}), *(previews or {})]:
            safe_name(kind, where, f"image kind of view {name}", DatasetError)
        C = len(self.colors)
        H, W = camera.height, camera.width
        stokes = np.asarray(stokes, dtype=np.float32)
        if stokes.shape != (4, H, W, C):
            raise ValueError(f"stokes must be [4, {H}, {W}, {C}], got {stokes.shape}")
        if np.shape(mask) != (H, W):
            raise ValueError(f"mask must be [{H}, {W}], got {np.shape(mask)}")
        files = {"stokes": f"stokes/{name}.exr", "mask": f"masks/{name}.png"}
        chans = {f"S{k}.{c}": stokes[k, ..., j] for k in range(4) for j, c in enumerate(self.colors)}
        write_exr(self.root / files["stokes"], chans)
        save_png_atomic(self.root / files["mask"], np.where(mask, 255, 0).astype(np.uint8))
        if normal is not None:
            files["normal"] = f"normals/{name}.exr"
            write_exr(self.root / files["normal"], {f"N.{a}": normal[..., i] for i, a in enumerate("XYZ")})
        if depth is not None:
            files["depth"] = f"depth/{name}.exr"
            write_exr(self.root / files["depth"], {"Z": depth})
        for kind, ch in (extras or {}).items():
            files[kind] = f"{kind}/{name}.exr"
            write_exr(self.root / files[kind], ch)
        for kind, img in (pngs or {}).items():
            files[kind] = f"{kind}/{name}.png"
            save_png_atomic(self.root / files[kind], img)
        for kind, img in (previews or {}).items():
            files[f"preview_{kind}"] = f"preview/{name}_{kind}.png"
            save_png_atomic(self.root / files[f"preview_{kind}"], img)
        view = View(name=name, camera=camera, files=files)
        sums = {k: [(self.root / f).stat().st_size, file_sha256(self.root / f)] for k, f in files.items()}
        save_json_atomic(self.marker(name), {**view.to_json(), "files_sha256": sums})
        return view

    def finished_views(self, names: list[str]) -> list[View]:
        return [View.from_json(json.loads(self.marker(n).read_text())) for n in names if self.is_done(n)]

    def finalize(self, names: list[str], meta: dict) -> Dataset:
        """Write dataset.json (views in `names` order) and cameras.npz; every view must be done."""
        missing = [n for n in names if not self.is_done(n)]
        if missing:
            raise DatasetError(f"cannot finalize {self.root}: views not rendered yet: {missing[:5]}...")
        views = self.finished_views(names)
        W, H = views[0].camera.width, views[0].camera.height
        full = {
            "format": FORMAT_NAME,
            "version": FORMAT_VERSION,
            "width": W,
            "height": H,
            "colors": list(self.colors),
            "stokes_frame": STOKES_FRAME,
            "camera_convention": "OpenCV: x right, y down, z forward; K maps to 0-based pixel indices "
            "(pixel (u, v) has its centre at u, v); w2c is world-to-camera",
            **meta,
            "views": [v.to_json() for v in views],
        }
        from .interop.idr import write_cameras_npz

        write_cameras_npz(self.root / "cameras.npz", [v.camera for v in views], meta.get("bbox"))
        save_json_atomic(self.root / "dataset.json", full)
        return Dataset(root=self.root, meta=full, views=views)
