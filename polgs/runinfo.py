"""What a run was fitted on, and the checks that keep two datasets or two runs from being mixed.

- `fingerprint_views`: the views a fit trains on — count, size, names, cameras and a hash of every
  view's mask and Stokes image (the arrays the trainer reads, so it covers every layout) — and the ground
  truth eval measures against: each view's normals and depth and the GT mesh.ply. The trainer stores it
  in checkpoint.npz; `polgs fit --resume` refuses a checkpoint made on other data.
- run/run.json (`RUN_FILE`): the fingerprint of the dataset a run was fitted on, and once the fit has
  finished the SHA-256 of every render it wrote. `polgs eval` refuses a GT dataset with another
  fingerprint and renders that are not the ones its fit wrote (docs/dataset-format.md, "Run folder").
- run/checkpoint.npz: `pack_checkpoint` merges the components' state dicts (docs/dataset-format.md,
  "Run folder"); `open_checkpoint` reads one back, refusing another dataset's, `checkpoint_states` splits
  it into the components' states again (reading the version-1 layout too).
- `prepare_output`: a command that writes a folder refuses a non-empty one unless told `--force`,
  which empties it first (never a folder that holds the input or the working directory).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path

import numpy as np

from .atomic import write_json_atomic
from .dataset import DatasetError, file_sha256

RUN_FILE = "run.json"
RUN_FORMAT = "polgs-run"
RUN_VERSION = 1


def _digest(a: np.ndarray) -> str:
    a = np.ascontiguousarray(a)
    h = hashlib.sha256(f"{a.dtype.str}{a.shape}".encode())
    h.update(a.tobytes())
    return h.hexdigest()[:20]


def fingerprint_arrays(items, layout: str | None = None, source: str | None = None) -> dict:
    """Fingerprint of (name, camera, stokes [3+, H, W, C], mask [H, W]) per view (stokes as float32 s0..s2)."""
    names, cams, masks, stokes, size = [], [], [], [], None
    for name, cam, s, m in items:
        names.append(str(name))
        cams.append(np.round(np.r_[cam.K.ravel(), cam.w2c.ravel()], 9).tolist())
        masks.append(_digest(np.packbits(np.asarray(m, bool))))
        stokes.append(_digest(np.asarray(s[:3], np.float32)))
        size = size or [int(cam.width), int(cam.height)]
    return {"views": len(names), "width": size[0] if size else 0, "height": size[1] if size else 0,
            "layout": layout, "source": source, "names": names, "cameras": cams, "masks": masks,
            "stokes": stokes}


def _layout_and_source(dataset) -> tuple[str | None, str | None]:
    """('polgs' or the foreign layout the reader names in meta['source'], the dataset's folder)."""
    from .dataset import Dataset

    root = getattr(dataset, "root", None)
    src = getattr(dataset, "meta", {}).get("source") if isinstance(getattr(dataset, "meta", None), dict) else None
    layout = "polgs" if isinstance(dataset, Dataset) else (src.get("layout") if isinstance(src, dict) else None)
    return layout, (str(Path(root).resolve()) if root is not None else None)


def gt_digests(ds) -> dict:
    """Digests of the ground truth a fit does not train on but eval measures against: per view its normals
    (`normals`) and depth (`depths`), None where the layout has none, and the SHA-256 of the GT mesh.ply
    (`mesh`, None without one)."""
    from .interop.memory import has_kind

    out = {}
    for key, kind, read in (("normals", "normal", ds.normal), ("depths", "depth", ds.depth)):
        out[key] = [_digest(np.asarray(read(i), np.float32)) if has_kind(ds, i, kind) else None
                    for i in range(len(ds.views))]
    mesh = getattr(ds, "mesh_path", None)
    out["mesh"] = file_sha256(mesh)[:20] if mesh is not None and Path(mesh).is_file() else None
    return out


def fingerprint_views(views, dataset=None) -> dict:
    """Fingerprint of the trainer's views (polgs.views.TrainView list) of `dataset`, with its GT digests."""
    layout, source = _layout_and_source(dataset) if dataset is not None else (None, None)
    fp = fingerprint_arrays(((v.name, v.camera, v.s, v.mask) for v in views), layout, source)
    return {**fp, **gt_digests(dataset)} if dataset is not None else fp


def fingerprint_dataset(ds) -> dict:
    """Fingerprint of a dataset on disk (reads every view's Stokes image, mask, normals and depth)."""
    layout, source = _layout_and_source(ds)
    fp = fingerprint_arrays(((v.name, v.camera, ds.stokes(i), ds.mask(i)) for i, v in enumerate(ds.views)),
                            layout, source)
    return {**fp, **gt_digests(ds)}


def differences(recorded: dict, actual: dict, stokes: bool = True) -> list[str]:
    """What differs between two fingerprints, in words ([] when they describe the same views)."""
    out = []
    if recorded.get("views") != actual.get("views"):
        out.append(f"{recorded.get('views')} views, the dataset has {actual.get('views')}")
    if (recorded.get("width"), recorded.get("height")) != (actual.get("width"), actual.get("height")):
        out.append(f"{recorded.get('width')}x{recorded.get('height')} images, the dataset's are "
                   f"{actual.get('width')}x{actual.get('height')}")
    if out:
        return out
    if recorded.get("names") != actual.get("names"):
        out.append("other view names")
    rc, ac = np.asarray(recorded.get("cameras", []), float), np.asarray(actual.get("cameras", []), float)
    if rc.shape != ac.shape or not np.allclose(rc, ac, rtol=1e-6, atol=1e-6):
        out.append("other cameras")
    names = actual.get("names", [])
    # the GT digests of a fingerprint made by an older polgs are absent: not compared; a run fitted on a
    # foreign layout compares geometry only (its GT was converted)
    for key, what in (("masks", "masks"), ("stokes", "Stokes images"), ("normals", "GT normals"),
                      ("depths", "GT depth")):
        if key != "masks" and not stokes or key not in recorded:
            continue
        bad = [n for n, a, b in zip(names, recorded.get(key, []), actual.get(key, [])) if a != b]
        if bad:
            out.append(f"other {what} (view{'s' if len(bad) > 1 else ''} {', '.join(bad[:4])}"
                       f"{', ...' if len(bad) > 4 else ''})")
    if stokes and "mesh" in recorded and recorded["mesh"] != actual.get("mesh"):
        out.append("another GT mesh.ply" if recorded["mesh"] and actual.get("mesh") else
                   "a GT mesh.ply where the fit's dataset had none" if actual.get("mesh") else "no GT mesh.ply")
    return out


# ------------------------------------------------------------------------------------- checkpoints
class _Arrays(dict):
    """The arrays of a checkpoint, all read (so a truncated member is found before any is used)."""

    @property
    def files(self) -> list[str]:
        return list(self)


def open_checkpoint(path: Path, fingerprint: dict | None = None) -> tuple[_Arrays, dict]:
    """(arrays, meta) of run/checkpoint.npz; DatasetError naming the file when it is unreadable, or when
    `fingerprint` is given and the checkpoint was made on another dataset."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"--resume: no checkpoint at {path}")
    try:
        with np.load(path) as data:
            arrays = _Arrays({k: data[k] for k in data.files})
        meta = json.loads(bytes(arrays["meta"]).decode())
        if not isinstance(meta, dict) or "iteration" not in meta:
            raise ValueError("its meta record lacks the iteration")
    except Exception as e:  # zipfile.BadZipFile, EOFError, KeyError, ValueError, OSError ...
        raise DatasetError(f"{path} is truncated or corrupt ({type(e).__name__}: {str(e).strip() or 'no detail'}); "
                           "remove it to start over") from None
    recorded = meta.get("dataset")
    if fingerprint is not None and recorded is not None:
        diff = differences(recorded, fingerprint)
        if diff:
            raise DatasetError(f"{path} was made on another dataset ({recorded.get('source') or 'unknown'}): "
                               f"{'; '.join(diff)}; fit into a new folder, or use the checkpoint's dataset")
    return arrays, meta


CHECKPOINT_VERSION = 2  # meta["version"]; absent: version 1, the layout before components owned their state


def pack_checkpoint(states: dict[str, dict], meta: dict) -> dict[str, np.ndarray]:
    """The members of checkpoint.npz from each component's state_dict(): its arrays as
    '<component>.<key>', every other value (numbers, strings, rng states) in the JSON member 'meta' under
    meta['state'][component][key], next to `meta` (iteration, config, dataset fingerprint)."""
    arrays, rest = {}, {}
    for comp, st in states.items():
        for k, v in st.items():
            if isinstance(v, np.ndarray):
                arrays[f"{comp}.{k}"] = v
            else:
                rest.setdefault(comp, {})[k] = v
    meta = {**meta, "version": CHECKPOINT_VERSION, "state": rest}
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    return arrays


def checkpoint_states(path: Path, arrays: dict, meta: dict) -> dict[str, dict]:
    """Each component's state (the inverse of pack_checkpoint) from open_checkpoint's (arrays, meta);
    reads version 1 too. DatasetError naming the file for a version this polgs does not know."""
    version = meta.get("version", 1)
    if version not in (1, CHECKPOINT_VERSION):
        raise DatasetError(f"{path} is a version {version} checkpoint; this polgs reads versions 1 and "
                           f"{CHECKPOINT_VERSION} (a newer polgs wrote it)")
    arrays = {k: v for k, v in arrays.items() if k != "meta"}
    states: dict[str, dict] = {}
    if version == 1:  # envmap -> env.texels; the rngs and the view order lived in meta
        if "envmap" in arrays:
            arrays["env.texels"] = arrays.pop("envmap")
        old = {"views": {"order": "order", "rng": "rng"}, "dens": {"rng": "densify_rng"}}
        for comp, keys in old.items():
            states[comp] = {k: meta[m] for k, m in keys.items() if m in meta}
    else:
        states = {comp: dict(st) for comp, st in meta.get("state", {}).items()}
    for name, a in arrays.items():
        comp, _, key = name.partition(".")
        states.setdefault(comp, {})[key] = a
    return states


def checkpoint_meta(path: Path) -> dict:
    """The meta record (iteration, config, dataset fingerprint, ...) of a checkpoint."""
    return open_checkpoint(path)[1]


def trim_log(path: Path, iteration: int) -> None:
    """Drop the lines of log.jsonl past `iteration` (written after the checkpoint a resume starts from)."""
    path = Path(path)
    if not path.is_file():
        return
    keep = []
    for line in path.read_text().splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:  # a line cut by a kill
            continue
        if isinstance(rec, dict) and rec.get("iteration", 0) <= iteration:
            keep.append(line)
    from .atomic import write_atomic

    write_atomic(path, lambda tmp: tmp.write_text("".join(k + "\n" for k in keep)))


# ---------------------------------------------------------------------------------------- run.json
def write_run_record(run_dir: Path, fingerprint: dict, renders: dict[str, str] | None = None) -> None:
    """run/run.json: the dataset fingerprint, and (finished fits) the SHA-256 of each render."""
    from . import __version__

    rec = {"format": RUN_FORMAT, "version": RUN_VERSION, "polgs": __version__, "finished": renders is not None,
           "dataset": fingerprint, "renders": renders}
    write_json_atomic(Path(run_dir) / RUN_FILE, rec)


def render_hashes(run_dir: Path, names: list[str]) -> dict[str, str]:
    return {n: file_sha256(Path(run_dir) / "renders" / f"{n}.exr") for n in names}


def read_run_record(run_dir: Path) -> dict:
    path = Path(run_dir) / RUN_FILE
    if not Path(run_dir).is_dir():
        raise DatasetError(f"no run folder at {run_dir}")
    if not path.is_file():
        raise DatasetError(f"{run_dir} has no {RUN_FILE}: it is not the output folder of a `polgs fit` "
                           "(or one made by an older polgs; fit it again)")
    try:
        rec = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DatasetError(f"{path} is not valid JSON: {e}") from None
    if not isinstance(rec, dict) or rec.get("format") != RUN_FORMAT or not isinstance(rec.get("dataset"), dict):
        raise DatasetError(f"{path} is not a polgs run record")
    return rec


def check_run_against(run_dir: Path, gt) -> dict:
    """Refuse to evaluate a run against another dataset than it was fitted on, or renders its fit did not
    write (left by an earlier fit, or modified). Returns the run record."""
    run_dir = Path(run_dir)
    rec = read_run_record(run_dir)
    if not rec.get("finished") or not isinstance(rec.get("renders"), dict):
        raise DatasetError(f"the fit in {run_dir} has not finished (no renders recorded in {RUN_FILE}); "
                           "finish it with `polgs fit ... --resume`")
    fp = fingerprint_dataset(gt)
    # a run fitted on a foreign layout saw Stokes converted to our frame: compare geometry, not bits
    diff = differences(rec["dataset"], fp, stokes=rec["dataset"].get("layout") == "polgs")
    if diff:
        raise DatasetError(f"{run_dir} was fitted on another dataset than {gt.root} "
                           f"({rec['dataset'].get('source') or 'unknown'}): {'; '.join(diff)}")
    for v in gt.views:
        p = run_dir / "renders" / f"{v.name}.exr"
        want = rec["renders"].get(v.name)
        if not p.is_file():
            raise DatasetError(f"{p} is missing (its fit wrote it; the run folder was changed)")
        if want is None or file_sha256(p) != want:
            raise DatasetError(f"{p} is not the render its fit wrote (left over from an earlier fit, or "
                               "modified); fit again with --force")
    return rec


# -------------------------------------------------------------------------------------- out folders
def _is_within(a: Path, b: Path) -> bool:
    """a == b or a lies inside b (both resolved)."""
    try:
        a.relative_to(b)
        return True
    except ValueError:
        return False


def prepare_output(out: str | os.PathLike, force: bool, inputs: tuple = (), what: str = "output folder",
                   hint: str = "") -> Path:
    """Make `out` an empty, writable folder: a non-empty one is refused unless `force`, which empties it
    (refused when it is or holds an input, the working directory or the home folder). Lock files
    (polgs/folderlock.py) do not count and stay: the caller holds the folder's lock first."""
    from .folderlock import is_lock_file

    out = Path(out)
    if out.exists() and not out.is_dir():
        raise DatasetError(f"{what} {out} exists and is not a folder")
    if out.is_dir() and any(not is_lock_file(p.name) for p in out.iterdir()):
        if not force:
            raise DatasetError(f"{what} {out} is not empty; choose a new folder, {hint}or pass --force to empty "
                               "it first")
        r = out.resolve()
        guards = [Path(i).resolve() for i in inputs] + [Path.cwd().resolve(), Path.home().resolve()]
        for g in guards:
            if _is_within(g, r):
                raise DatasetError(f"--force would empty {out}, which holds {g}; choose another {what}")
        for p in out.iterdir():
            if is_lock_file(p.name):  # this command's own lock (polgs/folderlock.py)
                continue
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p)
            else:
                p.unlink()
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as e:
        raise DatasetError(f"cannot write to {what} {out}: {e.strerror or e}") from None
    return out
