"""What a run was fitted on: the fingerprint of a dataset's views, and what differs between two.

`fingerprint_views`: the views a fit trains on — count, size, names, cameras and a hash of every view's
mask and Stokes image (the arrays the trainer reads, so it covers every layout) — and the ground truth eval
measures against: each view's normals and depth and the GT mesh.ply (`gt_digests`). The trainer stores it
in checkpoint.npz (polgs/checkpoint.py: `polgs fit --resume` refuses a checkpoint made on other data) and
run.json (polgs/runrecord.py: `polgs eval` refuses another GT dataset). `differences` says in words what
differs (docs/dataset-format.md, "Run folder").
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .dataset import Dataset
from .digest import array_digest, camera_key, file_sha256


def fingerprint_arrays(items, layout: str | None = None, source: str | None = None) -> dict:
    """Fingerprint of (name, camera, stokes [3+, H, W, C], mask [H, W]) per view (stokes as float32 s0..s2)."""
    names, cams, masks, stokes, size = [], [], [], [], None
    for name, cam, s, m in items:
        names.append(str(name))
        cams.append(camera_key(cam).tolist())
        masks.append(array_digest(np.packbits(np.asarray(m, bool))))
        stokes.append(array_digest(np.asarray(s[:3], np.float32)))
        size = size or [int(cam.width), int(cam.height)]
    return {"views": len(names), "width": size[0] if size else 0, "height": size[1] if size else 0,
            "layout": layout, "source": source, "names": names, "cameras": cams, "masks": masks,
            "stokes": stokes}


def _layout_and_source(dataset) -> tuple[str | None, str | None]:
    """('polgs' or the foreign layout the reader names in meta['source'], the dataset's folder)."""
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
        out[key] = [array_digest(np.asarray(read(i), np.float32)) if has_kind(ds, i, kind) else None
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
