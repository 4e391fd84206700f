"""Is a refactor numerically neutral? A tiny `polgs fit --threads 1` and a `--resume` continuation, digested.

    python bench/fit_identity.py DATASET OUT                      # -> OUT/digest.json
    python bench/fit_identity.py DATASET OUT --compare REF.json   # exit 1 naming what differs

Two fits on DATASET (a small one: `polsynth render scenes/blob.xml -o DS --views 6 --width 48 --height 48
--spp 16`, about a minute on one thread), both with `--threads 1` (bit-reproducible on LLVM) and a
schedule that puts the warm-up's end, two densifications and an opacity reset inside 240 iterations:

* `full`: 240 iterations in one go;
* `resumed`: 120 iterations, then `--resume --iterations 240` (the checkpoint's optimizer moments,
  density-control state and view order carried across).

The digest holds every logged loss term (not the rate), the SHA-256 of each run's surfels.ply and
envmap.exr (the learned environment exported through `EnvironmentCubemap.lookup`) and of each array in
its checkpoint.npz (the arrays, not the zip: its entries carry a time stamp). Make the
reference on the commit before the change, the comparison after it (docs/bench.md).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

FLAGS = ["--threads", "1", "--quiet", "--mesh", "none", "--n-init", "800", "--hull-grid", "32",
         "--env-resolution", "16", "--warmup", "60", "--densify.start", "40", "--densify.interval", "30",
         "--densify.stop", "120", "--densify.grad-threshold", "5e-6", "--densify.opacity-reset-every", "100", "--log-every", "10",
         "--checkpoint-every", "100"]


def _fit(dataset: str, run: Path, *extra: str) -> None:
    cmd = [sys.executable, "-m", "polgs.cli", "fit", dataset, "-o", str(run), *FLAGS, *extra]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        sys.exit(f"bench/fit_identity.py: {' '.join(cmd[2:])} failed (exit {r.returncode}): "
                 f"{r.stderr.strip().splitlines()[-1:] or ''}")


def digest(run: Path) -> dict:
    """Logged losses per line, and SHA-256 of surfels.ply, envmap.exr and every checkpoint array."""
    log = [{k: v for k, v in json.loads(line).items() if k != "it_per_s"}
           for line in (run / "log.jsonl").read_text().splitlines() if line.strip()]
    with np.load(run / "checkpoint.npz", allow_pickle=False) as z:
        ck = {k: hashlib.sha256(np.ascontiguousarray(z[k]).tobytes()).hexdigest() for k in sorted(z.files)}
    files = {f: hashlib.sha256((run / f).read_bytes()).hexdigest() for f in ("surfels.ply", "envmap.exr")}
    return {"log": log, **files, "checkpoint": ck}


def differences(ref: dict, new: dict, prefix: str = "") -> list[str]:
    """The keys (dotted; log lines by index) whose values differ."""
    if isinstance(ref, dict) and isinstance(new, dict):
        out = [f"{prefix}{k}" for k in sorted(set(ref) ^ set(new))]
        for k in sorted(set(ref) & set(new)):
            out += differences(ref[k], new[k], f"{prefix}{k}.")
        return out
    if isinstance(ref, list) and isinstance(new, list) and len(ref) == len(new):
        return [d for i, (a, b) in enumerate(zip(ref, new)) for d in differences(a, b, f"{prefix}{i}.")]
    return [] if ref == new else [prefix.rstrip(".")]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dataset", help="a small polgs dataset folder")
    ap.add_argument("out", help="scratch folder (emptied runs full/ and resumed/ go here)")
    ap.add_argument("--compare", default=None, help="a digest.json of a reference run: exit 1 when anything differs")
    args = ap.parse_args()
    if not os.path.isdir(args.dataset):
        sys.exit(f"bench/fit_identity.py: no dataset directory at {args.dataset}")
    ref = None
    if args.compare is not None:
        try:
            ref = json.loads(Path(args.compare).read_text())
        except (OSError, ValueError) as e:
            sys.exit(f"bench/fit_identity.py: --compare {args.compare}: {e}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    _fit(args.dataset, out / "full", "--iterations", "240", "--force")
    _fit(args.dataset, out / "resumed", "--iterations", "120", "--force")
    _fit(args.dataset, out / "resumed", "--iterations", "240", "--resume")
    d = {"full": digest(out / "full"), "resumed": digest(out / "resumed")}
    (out / "digest.json").write_text(json.dumps(d, indent=1) + "\n")
    print(f"bench/fit_identity.py: {out / 'digest.json'} (final loss {d['full']['log'][-1]['loss']:.6g}, "
          f"{d['full']['log'][-1]['surfels']} surfels)")
    if ref is not None:
        diff = differences(ref, d)
        if diff:
            sys.exit(f"bench/fit_identity.py: differs from {args.compare}: {', '.join(diff[:12])}"
                     f"{' …' if len(diff) > 12 else ''}")
        print(f"bench/fit_identity.py: identical to {args.compare}")


if __name__ == "__main__":
    main()
