"""`polgs eval run/ --gt dataset/`: compare a reconstruction with the dataset's ground truth (from Python:
`polgs.api.evaluate(run, gt)`, which checks first that the run was fitted on `gt`).

Writes run/metrics.json (protocols in polgs.metrics), a normal-error heat map per view
(run/eval/<view>_normal_err.png) and a one-page summary (run/eval/summary.html with summary.png: metrics,
loss curve, config and timing; polgs.summary).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import metrics as M
from .atomic import save_png_atomic, write_json_atomic
from .exr import read_exr, stack_channels
from .dataset import Dataset
from .outputs import read_render
from .runfolder import RunError
from .summary import write_summary
from .views import data_channels


def _heat(err_deg: np.ndarray, mask: np.ndarray, vmax: float = 45.0) -> np.ndarray:
    """Error heat map RGB uint8 (black outside the mask; blue 0° .. red ≥ vmax)."""
    t = np.clip(err_deg / vmax, 0, 1)
    rgb = np.stack([t, 1 - np.abs(2 * t - 1), 1 - t], -1)
    rgb[~mask] = 0
    return (rgb * 255).astype(np.uint8)


def _stack_rows(rows: list[np.ndarray]) -> np.ndarray:
    """Image rows [h_i, w_i, 3] one below the other, each padded with black to the widest (views of a
    dataset may differ in size)."""
    W = max(r.shape[1] for r in rows)
    return np.concatenate([np.pad(r, ((0, 0), (0, W - r.shape[1]), (0, 0))) for r in rows], 0)


def _read_rgb(path: Path) -> np.ndarray:
    return stack_channels(read_exr(path), ["R", "G", "B"], str(path))


@dataclass(frozen=True)
class ChamferReference:
    """The GT side of `polgs eval`'s Chamfer protocol, made once per dataset: n_points area-uniform points of
    gt's mesh, those that some camera sees, and the bounding-box diagonal that chamfer_rel divides by."""

    points: np.ndarray  # (k, 3), the visible GT points
    n_points: int
    n_dropped: int
    diag: float

    @classmethod
    def from_dataset(cls, gt: Dataset, masks: list[np.ndarray], n_points: int = 100_000) -> "ChamferReference":
        """masks: the GT masks of gt's views."""
        import trimesh

        gm = trimesh.load(gt.mesh_path, force="mesh", process=False)
        gpts = M.sample_surface(gm.vertices, gm.faces, n_points, seed=0)
        vis = M.visible_mask(gpts, [v.camera for v in gt.views], [gt.depth(i) for i in range(len(gt.views))], masks)
        diag = float(np.linalg.norm(gm.vertices.max(0) - gm.vertices.min(0)))
        return cls(gpts[vis], n_points, int((~vis).sum()), diag)

    def score(self, vertices: np.ndarray, faces: np.ndarray) -> dict:
        """chamfer, chamfer_rel (to the GT's bounding-box diagonal), accuracy, completeness, the protocol in
        words, of a mesh against this reference."""
        ppts = M.sample_surface(vertices, faces, self.n_points, seed=1)
        cd, acc, comp = M.chamfer(ppts, self.points)
        return {"chamfer": cd, "chamfer_rel": cd / self.diag, "chamfer_accuracy": acc, "chamfer_completeness": comp,
                "gt_bbox_diagonal": self.diag,
                "chamfer_protocol": f"{self.n_points} area-uniform points per mesh; GT points unseen by every camera "
                                    f"dropped ({self.n_dropped} of {self.n_points}); all predicted points kept; "
                                    "symmetric mean of nearest-neighbour distances"}


def evaluate(run_dir: str | Path, gt: Dataset, n_points: int = 100_000) -> dict:
    t0 = time.perf_counter()
    run_dir = Path(run_dir)
    if not (run_dir / "renders").is_dir():
        raise RunError(f"{run_dir} has no renders/ (is it the output folder of `polgs fit`?)")
    eval_dir = run_dir / "eval"
    eval_dir.mkdir(exist_ok=True)
    preds, gts, masks, per_view = [], [], [], []
    pol_stats, sil_stats, psnrs, diff_s0, spec_s0, gt_diff, gt_spec = [], [], [], [], [], [], []
    tiles = []
    dd = {k: [] for k in ("depths", "median_depths", "front_depths", "first_opacities", "first_depths", "alphas", "gt_depths",
                          "cameras")}
    for i, v in enumerate(gt.views):
        r = read_render(run_dir, v.name)
        m = gt.mask(i)
        gn = gt.normal(i)
        s_gt = gt.stokes(i)[:3]
        r["s"] = data_channels(r["s"], s_gt.shape[-1])  # a mono dataset is compared with the model's grey
        err = M.angular_error_deg(r["normal"], gn)
        preds.append(r["normal"])
        gts.append(gn)
        masks.append(m)
        s_gt_masked = s_gt * m[None, ..., None]
        psnrs.append(M.psnr(r["s"][0], s_gt_masked[0], m))
        st = M.polarization_stats(r["s"], s_gt, m)
        pol_stats.append(st)
        pv = M.pooled_polarization([st])
        sil_stats.append(M.silhouette_stats(r["alpha"], m))
        for k, val in (("depths", r["depth"]), ("median_depths", r.get("median_depth")),
                       ("front_depths", r.get("front_depth")),
                       ("first_opacities", r.get("first_opacity")), ("first_depths", r.get("first_depth")),
                       ("alphas", r["alpha"]),
                       ("gt_depths", gt.depth(i)), ("cameras", v.camera)):
            dd[k].append(val)
        diff_s0.append(r["diffuse"])
        spec_s0.append(r["specular"])
        gd, gs = gt.split_stokes(i, "diffuse"), gt.split_stokes(i, "specular")
        if gd is not None and gs is not None:
            gt_diff.append(gd[0])
            gt_spec.append(gs[0])
        per_view.append({"view": v.name, "normal_mae_deg": float(err[m].mean()), "psnr_s0": psnrs[-1],
                         "aop_err_deg": pv["aop_err_deg"], "aop_flip_frac": pv["aop_flip_frac"],
                         "dop_err": pv["dop_err"], **M.pooled_silhouette(sil_stats[-1:]),
                         "specular_share": M.specular_share(r["diffuse"], r["specular"], m)})
        heat = _heat(err, m)
        save_png_atomic(eval_dir / f"{v.name}_normal_err.png", heat)
        if len(tiles) < 6:
            nrm = (np.clip(r["normal"] * 0.5 + 0.5, 0, 1) * 255).astype(np.uint8)
            gnr = (np.clip(gn * 0.5 + 0.5, 0, 1) * 255).astype(np.uint8)
            tiles.append(np.concatenate([gnr, nrm, heat], 1))
    out = {
        "normal_mae_deg": M.normal_mae_deg(preds, gts, masks),
        **M.normal_mae_by_edge_distance(preds, gts, masks),
        "psnr_s0": float(np.mean(psnrs)),
        **M.pooled_polarization(pol_stats),
        **M.pooled_silhouette(sil_stats),
        **M.depth_diagnostics(masks=masks, **dd),
        "specular_share": M.specular_share(diff_s0, spec_s0, masks),
        "gt_specular_share": (M.specular_share(gt_diff, gt_spec, masks) if len(gt_spec) == len(masks) else None),
        "views": len(gt.views),
    }
    env_path, gt_env = run_dir / "envmap.exr", gt.envmap_path
    if env_path.is_file() and gt_env is not None and gt_env.is_file():
        dirs = M.reflected_directions(gts, masks, [v.camera for v in gt.views])
        out.update(M.environment_error(_read_rgb(env_path), _read_rgb(gt_env), dirs))
    else:
        out["env_note"] = "no envmap.exr in the run or no GT environment in the dataset"
    mesh_path = run_dir / "mesh.ply"
    if gt.mesh_path is not None and gt.mesh_path.is_file() and mesh_path.is_file():
        import trimesh

        pm = trimesh.load(mesh_path, force="mesh", process=False)
        out.update(ChamferReference.from_dataset(gt, masks, n_points).score(pm.vertices, pm.faces))
    else:
        out["chamfer"] = None
        out["chamfer_note"] = "no mesh.ply in the run or no GT mesh in the dataset"
    out["per_view"] = per_view
    write_json_atomic(run_dir / "metrics.json", out)  # strict JSON: NaN/inf (e.g. PSNR of a perfect s0) -> null
    if tiles:
        save_png_atomic(eval_dir / "summary.png", _stack_rows(tiles))
    write_summary(eval_dir / "summary.html", out, run_dir, eval_seconds=time.perf_counter() - t0)
    return out
