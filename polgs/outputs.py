"""What `polgs fit` leaves in run/: per-view renders, the environment, the mesh, the surfels.

run/
  config.json            the resolved FitConfig
  run.json               dataset fingerprint and render hashes (polgs.runrecord; docs/dataset-format.md)
  log.jsonl              one JSON line per logged iteration
  checkpoint.npz         resumable state
  surfels.ply            surfels in the 3DGS attribute layout at SH degree 3 (graphdeco, SIBR, SuperSplat)
  envmap.exr             the learned environment, lat-long in polgs.latlong's convention (as the dataset's)
  envmap_mitsuba.exr     the same environment in Mitsuba's lat-long layout (polgs.latlong), for scene.xml
  mesh.ply               triangle mesh (TSDF fusion of the rendered depth, outputs.mesh_depth; Poisson as an
                         option), wound outward, with vertex normals (area-weighted face normals) and vertex colours
                         (the fitted diffuse of the 4 nearest surfels, opacity-weighted, linear, 8-bit; polgs.mesh);
                         with envmap_mitsuba.exr and scene.xml not written under --mesh none
  scene.xml              Mitsuba scene of the reconstruction (mesh, envmap_mitsuba.exr, pplastic), for polsynth
  renders/<view>.exr     per view: S0.R..S2.B, diffuse D.*, specular L.*, normal N.*, depth Z (alpha-weighted
                         mean), median depth ZM (where T first drops below 0.5; 0 elsewhere), front depth ZF
                         (where T first drops below FRONT_LEVEL, 0.9; 0 elsewhere), the opacity
                         O1 and depth Z1 of the first surfel each ray meets (0 where none), alpha A
  renders/<view>_*.png   previews: s0, normal, diffuse, specular
  fit_summary.json       views, surfels, mesh_faces, train_seconds, iterations, peak_rss_mb, machine (`polgs fit`;
                         machine: backend, threads, cores, tile layout, LLVM CPU / lanes / gathers: polgs.api.machine)
`polgs eval` adds (polgs.evaluate, polgs.summary):
  metrics.json           the metrics (protocols in polgs.metrics)
  eval/summary.html      metrics, per-view table, loss curve (log.jsonl), config, timing
  eval/summary.png       GT normals | rendered normals | angular error, for up to six views
  eval/<view>_normal_err.png
"""

from __future__ import annotations

from pathlib import Path

import drjit as dr
import numpy as np

from .atomic import save_png_atomic
from .exr import read_exr, stack_channels, write_exr


FRONT_LEVEL = 0.9
"""The front depth (EXR channel ZF, the depth the mesh fuses by default): where the transmittance first falls
below this, i.e. the first surfel at which the ray has gathered 10 % opacity: the front of a translucent
stack, where the silhouettes put the surface (docs/roundtrip.md "Which depth the mesh fuses, and the dilation on a second seed")."""

MESH_DEPTHS = {"mean": "depth", "median": "median_depth", "front": "front_depth"}
"""outputs.mesh_depth -> the render_all key the TSDF fuses."""


def _png(path: Path, img: np.ndarray) -> None:
    save_png_atomic(path, np.clip(img * 255 + 0.5, 0, 255).astype(np.uint8))


def tonemap(x: np.ndarray) -> np.ndarray:
    """sRGB-ish preview of linear radiance."""
    return np.clip(x, 0, 1) ** (1 / 2.2)


def render_all(trainer, out_dir: Path) -> list[dict]:
    """Render every training view with the final model; write EXRs and previews; return host arrays."""
    out_dir.mkdir(parents=True, exist_ok=True)
    results = []
    with dr.suspend_grad():
        for v, dv in zip(trainer.views, trainer.dev):
            r = trainer.render_view(dv, None)
            s0, s1, s2, out, L, C = r.s0, r.s1, r.s2, r.raster, r.specular, r.diffuse
            H, W = v.camera.height, v.camera.width
            a = np.asarray(out.alpha.array).reshape(H, W)
            nrm = np.asarray(out.normal.array).reshape(H, W, 3)
            depth = np.asarray(out.depth.array).reshape(H, W) / np.maximum(a, 1e-6)
            mdepth, first_op, first_d = (np.asarray(x.array).reshape(H, W) for x in out.surface_probe())
            fdepth = np.asarray(out.surface_probe(FRONT_LEVEL)[0].array).reshape(H, W)
            nl = np.linalg.norm(nrm, axis=-1, keepdims=True)
            nunit = np.where(nl > 1e-8, nrm / np.maximum(nl, 1e-8), 0.0)
            S = [np.asarray(x.array).reshape(H, W, 3) for x in (s0, s1, s2)]
            Ci = np.asarray(C.array).reshape(H, W, 3)
            Li = np.asarray(L.array).reshape(H, W, 3)
            ch = {f"S{k}.{c}": S[k][..., j] for k in range(3) for j, c in enumerate("RGB")}
            ch.update({f"D.{c}": Ci[..., j] for j, c in enumerate("RGB")})
            ch.update({f"L.{c}": Li[..., j] for j, c in enumerate("RGB")})
            ch.update({f"N.{c}": nunit[..., j] for j, c in enumerate("XYZ")})
            ch.update({"Z": np.where(a > 1e-6, depth, 0.0), "ZM": mdepth, "ZF": fdepth, "O1": first_op, "Z1": first_d, "A": a})
            write_exr(out_dir / f"{v.name}.exr", ch)
            _png(out_dir / f"{v.name}_s0.png", tonemap(S[0]))
            _png(out_dir / f"{v.name}_normal.png", nunit * 0.5 + 0.5)
            _png(out_dir / f"{v.name}_diffuse.png", tonemap(Ci))
            _png(out_dir / f"{v.name}_specular.png", tonemap(Li))
            results.append({"name": v.name, "camera": v.camera, "s": np.stack(S), "normal": nunit,
                            "depth": depth, "median_depth": mdepth, "front_depth": fdepth, "first_opacity": first_op,
                            "first_depth": first_d, "alpha": a, "diffuse": Ci, "specular": Li})
    return results


def read_render(run_dir: Path, name: str) -> dict[str, np.ndarray]:
    """One view's render from run/renders/<name>.exr as arrays (s [3,H,W,3], normal, depth, alpha; and
    median_depth, front_depth, first_opacity and first_depth where the run wrote them)."""
    path = run_dir / "renders" / f"{name}.exr"
    ch = read_exr(path)
    s = np.stack([stack_channels(ch, [f"S{k}.{c}" for c in "RGB"], str(path)) for k in range(3)])
    return {"s": s, "normal": stack_channels(ch, ["N.X", "N.Y", "N.Z"], str(path)), "depth": ch["Z"],
            "alpha": ch["A"], "diffuse": stack_channels(ch, ["D.R", "D.G", "D.B"], str(path)),
            "specular": stack_channels(ch, ["L.R", "L.G", "L.B"], str(path)),
            **({"median_depth": ch["ZM"]} if "ZM" in ch else {}),
            **({"front_depth": ch["ZF"]} if "ZF" in ch else {}),
            **({"first_opacity": ch["O1"]} if "O1" in ch else {}),
            **({"first_depth": ch["Z1"]} if "Z1" in ch else {})}


def fuse_mesh(renders: list[dict], key: str, method: str, resolution: int, alpha_min: float):
    """(vertices, faces facing outward) of the mesh fused from the renders' depth `key` (a MESH_DEPTHS value
    or "first_depth") over the pixels with alpha > alpha_min: `polgs fit`'s mesh.ply (method, resolution,
    alpha_min: OutputsConfig's mesh, mesh_resolution, mesh_alpha). Each render is a dict of `render_all` (or
    `read_render` with "camera" added)."""
    from .mesh import mesh_from_depth, orient_outward

    # the probes read 0 where the ray never crosses their level: those pixels are left out
    masks = [(r["alpha"] > alpha_min) & ((r[key] > 0) if key != "depth" else True) for r in renders]
    v, f = mesh_from_depth([r[key] for r in renders], masks, [r["camera"] for r in renders],
                           normals=[r["normal"] for r in renders], method=method, resolution=resolution)
    return v, orient_outward(v, f)


def write_outputs(trainer, run_dir: Path, log=print) -> dict:
    """Renders, environment, mesh and surfels of a finished Trainer; `log` gets the status lines (no prefix)."""
    from .rotation import quat_normals
    from .interop.outputs import (mitsuba_envmap_image, write_envmap_exr, write_mesh, write_mitsuba_scene,
                                  write_surfels_ply)
    from .mesh import surfel_colors, vertex_normals

    cfg = trainer.cfg
    renders = render_all(trainer, run_dir / "renders")
    env = trainer.env.to_latlong(128)
    write_envmap_exr(run_dir / "envmap.exr", env)
    h = trainer.model.host_activated()
    normals = quat_normals(h["quats"])
    write_surfels_ply(run_dir / "surfels.ply", h["means"], normals, h["colors"], h["opacities"], h["scales"],
                      h["quats"])
    info = {"views": len(renders), "surfels": trainer.model.n}
    if cfg.outputs.mesh != "none":
        try:
            v, f = fuse_mesh(renders, MESH_DEPTHS[cfg.outputs.mesh_depth], cfg.outputs.mesh,
                             cfg.outputs.mesh_resolution, cfg.outputs.mesh_alpha)
            write_mesh(run_dir / "mesh.ply", v, f, normals=vertex_normals(v, f),
                       colors=surfel_colors(v, h["means"], h["colors"], h["opacities"]))
            info["mesh_faces"] = int(len(f))
            # a Mitsuba scene of the reconstruction: mesh + learned environment + a pplastic approximation
            write_envmap_exr(run_dir / "envmap_mitsuba.exr", mitsuba_envmap_image(env))
            w = h["opacities"][:, None]
            diffuse = (h["colors"] * w).sum(0) / max(float(w.sum()), 1e-9)
            cams = [r["camera"] for r in renders]
            extra = {}
            if cfg.model.roughness:  # the learned roughness, opacity-weighted mean (pplastic has one alpha)
                extra["roughness"] = float((h["roughness"] * w[:, 0]).sum() / max(float(w.sum()), 1e-9))
            try:
                write_mitsuba_scene(run_dir / "scene.xml", "mesh.ply", "envmap_mitsuba.exr", diffuse_rgb=diffuse,
                                    ior=trainer.eta, cameras=cams, **extra)
            except ValueError:  # cameras Mitsuba's perspective sensor cannot express: scene without sensors
                write_mitsuba_scene(run_dir / "scene.xml", "mesh.ply", "envmap_mitsuba.exr", diffuse_rgb=diffuse,
                                    ior=trainer.eta, **extra)
        except ValueError as e:
            log(f"warning: no mesh written: {e}")
    return info
