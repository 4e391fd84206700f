"""run/run.json (`RUN_FILE`): the fingerprint of the dataset a run was fitted on (polgs/fingerprint.py) and,
once the fit has finished, the SHA-256 of every render it wrote. `polgs eval` refuses a GT dataset with
another fingerprint and renders that are not the ones its fit wrote (`check_run_against`;
docs/dataset-format.md, "Run folder"). Its errors are `RunError`s (polgs/runfolder.py).
"""

from __future__ import annotations

import json
from pathlib import Path

from . import __version__
from .atomic import write_json_atomic
from .digest import file_sha256
from .fingerprint import differences, fingerprint_dataset
from .runfolder import RunError

RUN_FILE = "run.json"
RUN_FORMAT = "polgs-run"
RUN_VERSION = 1


def write_run_record(run_dir: Path, fingerprint: dict, renders: dict[str, str] | None = None) -> None:
    """run/run.json: the dataset fingerprint, and (finished fits) the SHA-256 of each render."""
    rec = {"format": RUN_FORMAT, "version": RUN_VERSION, "polgs": __version__, "finished": renders is not None,
           "dataset": fingerprint, "renders": renders}
    write_json_atomic(Path(run_dir) / RUN_FILE, rec)


def render_hashes(run_dir: Path, names: list[str]) -> dict[str, str]:
    return {n: file_sha256(Path(run_dir) / "renders" / f"{n}.exr") for n in names}


def read_run_record(run_dir: Path) -> dict:
    path = Path(run_dir) / RUN_FILE
    if not Path(run_dir).is_dir():
        raise RunError(f"no run folder at {run_dir}")
    if not path.is_file():
        raise RunError(f"{run_dir} has no {RUN_FILE}: it is not the output folder of a `polgs fit` "
                           "(or one made by an older polgs; fit it again)")
    try:
        rec = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise RunError(f"{path} is not valid JSON: {e}") from None
    if not isinstance(rec, dict) or rec.get("format") != RUN_FORMAT or not isinstance(rec.get("dataset"), dict):
        raise RunError(f"{path} is not a polgs run record")
    return rec


def check_run_against(run_dir: Path, gt) -> dict:
    """Refuse to evaluate a run against another dataset than it was fitted on, or renders its fit did not
    write (left by an earlier fit, or modified). Returns the run record."""
    run_dir = Path(run_dir)
    rec = read_run_record(run_dir)
    if not rec.get("finished") or not isinstance(rec.get("renders"), dict):
        raise RunError(f"the fit in {run_dir} has not finished (no renders recorded in {RUN_FILE}); "
                           "finish it with `polgs fit ... --resume`")
    fp = fingerprint_dataset(gt)
    # a run fitted on a foreign layout saw Stokes converted to our frame: compare geometry, not bits
    diff = differences(rec["dataset"], fp, stokes=rec["dataset"].get("layout") == "polgs")
    if diff:
        raise RunError(f"{run_dir} was fitted on another dataset than {gt.root} "
                           f"({rec['dataset'].get('source') or 'unknown'}): {'; '.join(diff)}")
    for v in gt.views:
        p = run_dir / "renders" / f"{v.name}.exr"
        want = rec["renders"].get(v.name)
        if not p.is_file():
            raise RunError(f"{p} is missing (its fit wrote it; the run folder was changed)")
        if want is None or file_sha256(p) != want:
            raise RunError(f"{p} is not the render its fit wrote (left over from an earlier fit, or "
                               "modified); fit again with --force")
    return rec
