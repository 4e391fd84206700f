"""bench/curve.py writes one fit's outputs at several iterations: the last stop is the uninterrupted fit's,
byte for byte, every stop is a run folder `polgs eval` reads, and bad stops are one line."""

import hashlib
import json

import pytest

from bench_scripts import load, sphere_dataset
from cli_runner import run_main

FLAGS = ["--iterations", "6", "--threads", "1", "--n-init", "300", "--hull-grid", "32", "--mesh-resolution", "32"]


@pytest.fixture(scope="module")
def sphere(tmp_path_factory):
    return sphere_dataset(tmp_path_factory, "sphere-curve")


def _sha(p):
    return hashlib.sha256(p.read_bytes()).hexdigest()


def test_the_last_stop_is_the_uninterrupted_fit(sphere, tmp_path):
    from polgs.api import fit
    from polgs.cli import _parse

    args = _parse("fit", [str(sphere), "-o", str(tmp_path / "fit"), *FLAGS])
    fit(sphere, tmp_path / "fit", args.config, args.run)
    bc = load("curve")
    r = run_main(bc.main, [str(sphere), str(tmp_path / "c"), "--at", "3", "6", "--gt", str(sphere), "--", *FLAGS],
                 prog="bench/curve.py")
    assert r.returncode == 0, r.stderr
    last, first = tmp_path / "c" / "it00006", tmp_path / "c" / "it00003"
    for name in ("surfels.ply", "mesh.ply", "envmap.exr"):
        assert _sha(last / name) == _sha(tmp_path / "fit" / name), name
    assert _sha(first / "surfels.ply") != _sha(last / "surfels.ply")  # three more steps moved the surfels
    s = json.loads((first / "fit_summary.json").read_text())
    assert s["iterations"] == 3 and 0 < s["train_seconds"] <= json.loads((last / "fit_summary.json").read_text())[
        "train_seconds"]
    from polgs import backend
    from polgs.raster import tile_layout

    mach = json.loads((tmp_path / "fit" / "fit_summary.json").read_text())["machine"]  # where polgs fit ran
    assert s["machine"] == mach and mach["threads"] == 1 and mach["tile_layout"] == str(tile_layout())
    assert mach["backend"] == backend.backend() and (mach["backend"] != "llvm" or mach["gathers"] in ("vector", "scalar"))
    rows = [ln for ln in r.stdout.splitlines() if ln.startswith("| 3 |") or ln.startswith("| 6 |")]
    assert len(rows) == 2  # one table row per stop
    m = json.loads((first / "metrics.json").read_text())  # the stop was evaluated as a run folder of its own
    assert rows[0] == "| 3 | " + " | ".join(f"{m[k] * s:.3f}" for k, _, s in bc.COLUMNS) + " |"


@pytest.mark.parametrize("at, msg", [(["3", "5"], "end at the fit's --iterations (6)"),
                                     (["4", "2", "6"], "must increase"), (["0", "6"], "from 1")])
def test_bad_stops_are_one_line(sphere, tmp_path, at, msg):
    r = run_main(load("curve").main, [str(sphere), str(tmp_path / "c"), "--at", *at, "--", *FLAGS],
                 prog="bench/curve.py")
    assert r.returncode == 2 and msg in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert not (tmp_path / "c").exists()  # refused before the run folder is made
