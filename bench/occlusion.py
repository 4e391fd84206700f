"""How well the occupancy grid of --occlusion tells blocked mirror rays, on a dataset's ground truth.

    python bench/occlusion.py DATASET [--grid 64] [--dilate 0] [--clearance 2] [--pixels 800] [--every 4]
    python bench/occlusion.py DATASET --run RUN     # and the blocked share of a fit's final surfels

For every `every`-th view, `pixels` random mask pixels: the GT surface point (GT camera z along the pixel's
ray) and the mirror ray about the GT normal. The GT mesh, sampled densely (200k points), is voxelized the
way the trainer voxelizes its surfels (polgs.occlusion.OccupancyGrid.from_points, one unit of weight per
point) and the rays are traced through it (GridTracer.visible, with the GT normal for the tangent-plane
rule); Mitsuba's exact ray cast against the same mesh is the reference. Prints, over the sampled rays, the
blocked fraction of each and the share of rays on which they agree (docs/method.md "Occlusion-aware
specular" quotes these on the built-in scenes). Needs Mitsuba (the `test` / `synth` extras).

With --run (a fit of DATASET: its checkpoint.npz), also the blocked share the trainer itself sees: the
run's final surfels voxelized as `--occlusion` voxelizes them, every `every`-th view rendered, and the mean
1 - V over its covered pixels (alpha > 0.5) of the mirror rays about the rendered normals (docs/roundtrip.md
"Occlusion" quotes these). A run fitted without --occlusion is measured the same way.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def gt_rays(ds, pixels: int, every: int, seed: int = 0):
    """(origins, mirror directions, normals) [M, 3] of sampled mask pixels of ds's GT depth and normals."""
    from polgs.envmap import reflect
    from polgs.mesh import backproject

    rng = np.random.default_rng(seed)
    out = [], [], []
    for i in range(0, len(ds.views), every):
        cam = ds.views[i].camera
        depth = ds.depth(i)
        sel = np.nonzero((ds.mask(i) & (depth > 0)).reshape(-1))[0]
        sel = np.sort(rng.choice(sel, min(pixels, len(sel)), replace=False))  # backproject's pixel order
        picked = np.zeros(depth.size, bool)
        picked[sel] = True
        x = backproject(depth, picked.reshape(depth.shape), cam)
        d = cam.pixel_rays()[1].reshape(-1, 3)[sel]
        n = ds.normal(i).reshape(-1, 3)[sel]
        n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        for lst, v in zip(out, (x, reflect(d, n), n)):
            lst.append(v)
    return tuple(np.concatenate(v) for v in out)


def exact_blocked(mesh_path: Path, origins: np.ndarray, dirs: np.ndarray, offset: float) -> np.ndarray:
    """[M] bool: the ray origin + offset dir + t dir (t > 0) meets the mesh (Mitsuba, llvm_ad_rgb)."""
    import mitsuba as mi

    mi.set_variant("llvm_ad_rgb")
    scene = mi.load_dict({"type": "scene", "mesh": {"type": "ply", "filename": str(mesh_path)}})
    o = (origins + dirs * offset).astype(np.float32)
    d = dirs.astype(np.float32)
    si = scene.ray_intersect(mi.Ray3f(mi.Point3f(*o.T), mi.Vector3f(*d.T)))
    return np.asarray(si.is_valid(), bool)


def measure(dataset, grid: int = 64, dilate: int = 0, clearance: float = 2.0, pixels: int = 800,
            every: int = 4) -> dict:
    """{"rays", "grid_blocked", "exact_blocked", "agreement"} of the dataset's GT geometry."""
    import trimesh

    from polgs import backend
    from polgs.dataset import load_dataset
    from polgs.occlusion import GridTracer, OccupancyGrid

    ds = load_dataset(dataset)
    if ds.mesh_path is None or not Path(ds.mesh_path).is_file():
        raise SystemExit(f"bench/occlusion.py: {dataset} has no GT mesh")
    mesh = trimesh.load(ds.mesh_path, force="mesh")
    pts, _ = trimesh.sample.sample_surface(mesh, 200_000, seed=0)
    g = OccupancyGrid.from_points(pts, np.ones(len(pts)), grid, dilate=dilate)
    x, r, n = gt_rays(ds, pixels, every)
    m = backend.ad()
    f = lambda a: m.Array3f(*np.asarray(a, np.float32).T)  # noqa: E731
    vis = np.asarray(GridTracer(g).visible(f(x), f(r), True, f(n), clearance)) > 0.5
    hit = exact_blocked(ds.mesh_path, x, r, 1e-3 * float(mesh.scale))
    return {"rays": int(len(x)), "grid_blocked": float((~vis).mean()), "exact_blocked": float(hit.mean()),
            "agreement": float((vis == ~hit).mean())}


def run_blocked_share(dataset, run, every: int = 4, grid: int | None = None) -> float:
    """Mean over every `every`-th view of the mean 1 - V over its covered pixels, for the final surfels of
    the fit in `run` (its checkpoint), traced as the trainer traces them (polgs.fit.occluded_specular)."""
    import dataclasses

    import drjit as dr

    from polgs import backend
    from polgs._xp import safe_normalize
    from polgs.checkpoint import checkpoint_states, open_checkpoint
    from polgs.config import FitConfig, RunSettings
    from polgs.dataset import load_dataset
    from polgs.fit import Trainer, occluded_specular
    from polgs.occlusion import GridTracer, OccupancyGrid

    ck = Path(run) / "checkpoint.npz"
    arrays, meta = open_checkpoint(ck)
    cfg = FitConfig.from_json(meta["config"])
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, occlusion=False))  # only the surfels are read
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        tr = Trainer(load_dataset(dataset), tmp, cfg, RunSettings(), progress=False)
        state = checkpoint_states(ck, arrays, meta)["model"]
        # a checkpoint from before --occlusion existed has no indirect radiance; only geometry and colour are read
        state.setdefault("indirect_raw", np.zeros((len(state["means"]), 3), np.float32))
        tr.model.load_host(state)
        tracer = GridTracer(OccupancyGrid.from_surfels(tr.model.host_activated(),
                                                       grid or cfg.model.occlusion_grid))
        m = backend.ad()
        shares = []
        for dv in tr.dev[::every]:
            _, out = tr.rasterize_view(dv)
            n = safe_normalize(dr.unravel(m.Array3f, out.normal.array))
            zero = dr.zeros(m.Array3f, dr.width(out.alpha.array))
            V = occluded_specular(tracer, dv, zero + 1.0, zero, out.alpha.array, out.depth.array, n)
            cov = np.asarray(out.alpha.array) > 0.5
            shares.append(1.0 - float(np.asarray(V[0])[cov].mean()))
    return float(np.mean(shares))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dataset")
    ap.add_argument("--grid", type=int, default=64, help="voxels per side (model.occlusion_grid)")
    ap.add_argument("--dilate", type=int, default=0, help="dilations of the grid (the trainer's: 0)")
    ap.add_argument("--clearance", type=float, default=2.0, help="tangent-plane clearance in voxels (the trainer's: 2)")
    ap.add_argument("--pixels", type=int, default=800, help="mask pixels per sampled view")
    ap.add_argument("--every", type=int, default=4, help="every k-th view is sampled")
    ap.add_argument("--run", default=None, help="a fit of DATASET: also the blocked share of its final surfels")
    a = ap.parse_args()
    if not os.path.isdir(a.dataset):
        sys.exit(f"bench/occlusion.py: no dataset directory at {a.dataset}")
    r = measure(a.dataset, a.grid, a.dilate, a.clearance, a.pixels, a.every)
    print(f"{a.dataset}: grid {a.grid}, dilate {a.dilate}, clearance {a.clearance}: {r['rays']} rays, blocked "
          f"grid {100 * r['grid_blocked']:.1f} % / exact {100 * r['exact_blocked']:.1f} %, agreement "
          f"{100 * r['agreement']:.1f} %")
    if a.run is not None:
        if not (Path(a.run) / "checkpoint.npz").is_file():
            sys.exit(f"bench/occlusion.py: no checkpoint.npz in {a.run}")
        print(f"{a.run}: its final surfels block {100 * run_blocked_share(a.dataset, a.run, a.every):.1f} % of the "
              "covered pixels' mirror rays")


if __name__ == "__main__":
    main()
