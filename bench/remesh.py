"""Re-mesh a finished run from its renders with each depth the renders carry, and score every mesh with
`polgs eval`'s Chamfer protocol: which depth `outputs.mesh_depth` should fuse, without refitting.

    python bench/remesh.py RUN DATASET                        # mean, median, front and first-hit depth, TSDF
    python bench/remesh.py RUN DATASET --depths front_depth --method poisson
    python bench/remesh.py RUN DATASET --depths front_depth --alpha 0.05   # fuse fainter pixels too

The meshes are `polgs fit`'s (polgs.outputs.fuse_mesh over run/renders/*.exr, the run's own resolution and alpha), the
scores `polgs eval`'s (polgs.evaluate.ChamferReference, made once): the row of the run's own `mesh_depth` is its
metrics.json's chamfer_rel (tests/test_bench_remesh.py). docs/roundtrip.md "After the fix: every scene at
128², `--no-pol` refitted, the two weights checked".
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from pathlib import Path

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from polgs.config import FitConfig, replace, validate  # noqa: E402
from polgs.dataset import load_dataset  # noqa: E402
from polgs.evaluate import ChamferReference  # noqa: E402
from polgs.outputs import MESH_DEPTHS, fuse_mesh, read_render  # noqa: E402

DEPTHS = (*MESH_DEPTHS.values(), "first_depth")
"""What the renders carry: the alpha-weighted mean, the median and front probes, the first surfel met (Z1)."""


def remesh(run: Path, dataset: Path, depths=DEPTHS, method: str = "tsdf", resolution: int | None = None,
           n_points: int = 100_000, alpha: float | None = None) -> dict[str, dict]:
    """{depth key: ChamferReference.score's dict} of run's renders fused with each depth (resolution, alpha
    None: the run's outputs.mesh_resolution, outputs.mesh_alpha)."""
    gt = load_dataset(dataset)
    outputs = FitConfig.from_json(json.loads((run / "config.json").read_text())).outputs
    resolution = outputs.mesh_resolution if resolution is None else resolution
    alpha = outputs.mesh_alpha if alpha is None else alpha
    renders = [{**read_render(run, v.name), "camera": v.camera} for v in gt.views]
    ref = ChamferReference.from_dataset(gt, [gt.mask(i) for i in range(len(gt.views))], n_points)
    out = {}
    for key in depths:
        if key not in renders[0]:
            raise ValueError(f"{run}/renders carry no {key} (a run written before that probe)")
        v, f = fuse_mesh(renders, key, method, resolution, alpha)
        out[key] = ref.score(v, f)
    return out


def main(argv=None) -> int:
    """Exit status and one-line errors as polgs's own commands (polgs/commandline.py)."""
    from polgs.commandline import run
    from polgs.errors import DatasetError

    argv = sys.argv[1:] if argv is None else list(argv)
    return run("bench/remesh.py", _main, argv, debug_env="POLGS_DEBUG", failures=(DatasetError,))


def _main(argv: list[str]) -> int:
    from polgs.commandline import UsageError

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--depths", default=",".join(DEPTHS), help=f"comma-separated, of {', '.join(DEPTHS)}")
    ap.add_argument("--method", default="tsdf", choices=("tsdf", "poisson"))
    ap.add_argument("--resolution", type=int, default=None, help="TSDF voxels (default: the run's)")
    ap.add_argument("--alpha", type=float, default=None,
                    help="fuse the pixels whose rendered alpha is above this (default: the run's outputs.mesh_alpha)")
    ap.add_argument("--json", type=Path, default=None, help="also write {depth: ChamferReference.score's dict} here")
    a = ap.parse_args(argv)
    depths = [d for d in a.depths.split(",") if d]
    if bad := [d for d in depths if d not in DEPTHS]:
        raise UsageError(f"--depths: unknown {', '.join(bad)} (choose from {', '.join(DEPTHS)})")
    for path in (a.run / "config.json", a.run / "renders"):
        if not path.exists():
            raise UsageError(f"{path}: missing (is {a.run} the output folder of `polgs fit`?)")
    for flag, key, value in (("--resolution", "mesh_resolution", a.resolution), ("--alpha", "mesh_alpha", a.alpha)):
        if value is not None:
            try:  # the config's own bounds (OutputsConfig's)
                validate(replace(FitConfig(), outputs=dataclasses.replace(FitConfig().outputs, **{key: value})))
            except ValueError as e:
                raise UsageError(f"{flag}: {e}") from None
    res = remesh(a.run, a.dataset, depths, a.method, a.resolution, alpha=a.alpha)
    if a.json is not None:
        a.json.write_text(json.dumps(res, indent=1))
    print(f"{a.run} against {a.dataset} ({a.method}): Chamfer rel % (accuracy / completeness)")
    for key, r in res.items():
        d = r["gt_bbox_diagonal"]
        print(f"  {key:13s} {100 * r['chamfer_rel']:.3f}  ({100 * r['chamfer_accuracy'] / d:.3f}"
              f" / {100 * r['chamfer_completeness'] / d:.3f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
