"""One view of a polsynth dataset: Mitsuba's Stokes image (+ optional diffuse/specular split) and
the pixel-centre ground-truth geometry (mask, world normals, camera z-depth).

The Stokes vector comes from Mitsuba's `stokes` integrator around `path`, whose frame is the
dataset's per-pixel camera frame (docs/conventions.md, "Stokes frame"; tests/test_polsynth_physics.py checks it against
Fresnel theory). The geometry is not taken from AOVs: one ray per pixel centre, through the
dataset's own camera, is intersected with the scene, so mask, normal and depth are exact at the
pixel centre (the `depth` AOV would be a box-filtered ray length measured from the near-plane
point; averaging across silhouettes corrupts both it and the normal AOV).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from polgs.camera import Camera
from polgs.dataset import MONO, RGB

from .rig import mitsuba_sensor_params
from .scene import LoadedScene, load_split_scene


@dataclass
class RenderedView:
    stokes: np.ndarray  # [4, H, W, C]
    mask: np.ndarray  # [H, W] bool
    normal: np.ndarray  # [H, W, 3] world, 0 outside the mask
    depth: np.ndarray  # [H, W] camera z, 0 outside the mask
    split: dict[str, np.ndarray] = field(default_factory=dict)  # 'diffuse'/'specular' -> [4, H, W, C]
    nonfinite: int = 0  # NaN/inf Stokes values replaced by 0


class ViewRenderer:
    """Renders views of one loaded scene with a single sensor updated through `mi.traverse`
    (the kernels compile once; later views are cache hits)."""

    def __init__(self, loaded: LoadedScene, width: int, height: int, spp: int, max_depth: int = 8,
                 split: bool = False):
        import mitsuba as mi

        self.mi = mi
        self.loaded = loaded
        self.width, self.height, self.spp = int(width), int(height), int(spp)
        self.colors = MONO if "mono" in loaded.variant else RGB
        lo, hi = loaded.bbox
        extent = float(np.linalg.norm(hi - lo))
        self.sensor = mi.load_dict({
            "type": "perspective",
            "fov": 40.0,
            "fov_axis": "x",
            "near_clip": max(1e-4 * extent, 1e-6),
            "far_clip": 1e4 * max(extent, 1.0),
            "film": {"type": "hdrfilm", "width": self.width, "height": self.height,
                     "pixel_format": "luminance" if self.colors == MONO else "rgb",
                     "rfilter": {"type": "box"}},
            "sampler": {"type": "independent", "sample_count": self.spp},
        })
        self.params = mi.traverse(self.sensor)
        self.integrator = mi.load_dict({"type": "stokes", "nested": {"type": "path", "max_depth": int(max_depth)}})
        # the split parts hide directly visible emitters (the background), so that
        # total = diffuse + specular + background holds for single-bounce light
        self.split_integrator = mi.load_dict({"type": "stokes", "nested": {
            "type": "path", "max_depth": int(max_depth), "hide_emitters": True}})
        self.scenes = {"total": loaded.scene}
        if split:
            self.scenes["diffuse"] = load_split_scene(loaded, "diffuse")
            self.scenes["specular"] = load_split_scene(loaded, "specular")

    def set_camera(self, cam: Camera) -> None:
        mi = self.mi
        if (cam.width, cam.height) != (self.width, self.height):
            raise ValueError(f"camera is {cam.width}x{cam.height}, the renderer {self.width}x{self.height}")
        p = mitsuba_sensor_params(cam)
        self.params["to_world"] = mi.Transform4f(mi.ScalarMatrix4f(p["to_world"]))
        self.params["x_fov"] = p["x_fov"]
        self.params["principal_point_offset_x"] = p["ppx"]
        self.params["principal_point_offset_y"] = p["ppy"]
        self.params.update()

    def _stokes(self, scene, seed: int, integrator=None) -> np.ndarray:
        img = np.array(self.mi.render(scene, sensor=self.sensor, integrator=integrator or self.integrator,
                                      seed=seed, spp=self.spp), dtype=np.float32)
        C = len(self.colors)
        H, W = self.height, self.width
        if C == 1 and img.shape == (H, W, 13):
            # mono variants: a luminance film, but the stokes integrator still names its AOVs S0.R S0.G S0.B ...
            # (three copies of the one mono value); keep one
            rgb = img[..., 1:].reshape(H, W, 4, 3)
            if not np.array_equal(rgb[..., 0], rgb[..., 1]) or not np.array_equal(rgb[..., 0], rgb[..., 2]):
                raise RuntimeError("mono film: the stokes integrator's R, G, B copies differ")
            return rgb[..., :1].transpose(2, 0, 1, 3)
        if img.shape != (H, W, 5 * C):
            raise RuntimeError(f"unexpected film layout {img.shape}; expected {H}x{W}x{5 * C} (colour + 4 Stokes)")
        return img[..., C:].reshape(H, W, 4, C).transpose(2, 0, 1, 3)

    def geometry(self, cam: Camera) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Mask, world shading normal and camera z at every pixel centre (one ray each)."""
        mi = self.mi
        o, d = cam.pixel_rays()
        H, W = self.height, self.width
        dd = d.reshape(-1, 3)
        ray = mi.Ray3f(mi.Point3f(*[mi.Float(np.full(len(dd), o[k], np.float32)) for k in range(3)]),
                       mi.Vector3f(*[mi.Float(dd[:, k].astype(np.float32)) for k in range(3)]))
        si = self.loaded.scene.ray_intersect(ray)
        mask = np.array(si.is_valid(), bool).reshape(H, W)
        n = np.array(si.sh_frame.n, np.float64).reshape(3, -1).T.reshape(H, W, 3)
        p = np.array(si.p, np.float64).reshape(3, -1).T.reshape(H, W, 3)
        z = p @ cam.w2c[2, :3] + cam.w2c[2, 3]
        n = np.where(mask[..., None], n, 0.0)
        z = np.where(mask, z, 0.0)
        return mask, n.astype(np.float32), z.astype(np.float32)

    def render(self, cam: Camera, seed: int) -> RenderedView:
        self.set_camera(cam)
        out = {k: self._stokes(s, seed, None if k == "total" else self.split_integrator)
               for k, s in self.scenes.items()}
        bad = 0
        for k, s in out.items():
            finite = np.isfinite(s)
            bad += int((~finite).sum())
            out[k] = np.where(finite, s, 0.0).astype(np.float32)
        mask, normal, depth = self.geometry(cam)
        total = out.pop("total")
        return RenderedView(total, mask, normal, depth, split=out, nonfinite=bad)
