"""`polsynth render` reruns and shards never trust a damaged view or mix settings (issue 10, items 4, 5, 10),
through the CLI in a subprocess; 16x16 images, 1-2 spp, 2 views."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import pytest

from polgs.dataset import load_dataset

from cli_runner import run_main
from polsynth_helpers import DIFFUSE_PPLASTIC, sphere_scene

ROOT = Path(__file__).resolve().parents[1]
SMALL = ("--views", 2, "--width", 16, "--height", 16, "--spp", 1)


def polsynth(*args, cwd=None):
    """`polsynth render ARGS`, its main run in this process as a subprocess would run it (tests/cli_runner.py)."""
    from polsynth.cli import main

    return run_main(main, ["render", *args], "polsynth", cwd=cwd or ROOT)


def refused(r, *needles, rc=2):
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == rc and len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    for n in needles:
        assert n in lines[0], (n, lines[0])


def test_rerun_re_renders_a_truncated_or_deleted_file_and_cleans_debris(tmp_path):
    xml = sphere_scene(tmp_path / "s.xml", DIFFUSE_PPLASTIC)
    out = tmp_path / "ds"
    assert polsynth(xml, "-o", out, *SMALL).returncode == 0
    p = out / "stokes" / "0001.exr"
    p.write_bytes(p.read_bytes()[:300])  # truncated after the marker was written
    (out / "masks" / "0000.png").unlink()
    debris = out / "stokes" / ".0000.k3j2.exr.part"  # what a killed write leaves
    debris.write_bytes(b"half")
    old = time.time() - 7200
    os.utime(debris, (old, old))
    r = polsynth(xml, "-o", out, *SMALL)
    assert r.returncode == 0, r.stderr
    assert "rendering 2 of views 0:2" in r.stderr and "dataset complete" in r.stderr
    ds = load_dataset(out)
    assert ds.stokes(1).shape == (4, 16, 16, 3) and ds.mask(0).any()
    assert not debris.exists()
    marker = json.loads((out / "views" / "0001.json").read_text())
    assert set(marker["files_sha256"]) == set(marker["files"])


def test_sensor_settings_and_referenced_files_are_pinned(tmp_path):
    import trimesh

    (tmp_path / "meshes").mkdir()
    trimesh.creation.icosphere(2).export(tmp_path / "meshes" / "ball.ply")
    xml = tmp_path / "ball.xml"
    xml.write_text('<scene version="3.0.0"><shape type="ply"><string name="filename" value="meshes/ball.ply"/>'
                   f'{DIFFUSE_PPLASTIC}</shape><emitter type="constant"/></scene>')
    out = tmp_path / "ds"
    sensor = ("--camera", "sensor", "--bits", 8)
    r = polsynth(xml, "-o", out, *SMALL, *sensor, "--views-range", "0:1", cwd=tmp_path)
    assert r.returncode == 0 and "1 of 2 views remain" in r.stderr, r.stderr
    refused(polsynth(xml, "-o", out, *SMALL, *sensor, "--mosaic", cwd=tmp_path), "other settings (mosaic)", rc=1)
    refused(polsynth(xml, "-o", out, *SMALL, *sensor, "--read-noise", 5, cwd=tmp_path), "sensor_model", rc=1)
    trimesh.creation.icosphere(3).export(tmp_path / "meshes" / "ball.ply")  # the mesh changed between shards
    refused(polsynth(xml, "-o", out, *SMALL, *sensor, "--views-range", "1:2", cwd=tmp_path), "scene_files_sha256", rc=1)


@pytest.mark.parametrize("args, needle", [
    (("--camera", "sensor", "--exposure", 0), "exposure"),
    (("--mosaic",), "--mosaic only apply to --camera sensor"),
    (("--views", 10**7), "--views must be in 1..10000"),
    (("--fov", 0), "--fov must be in (0, 180)"),
])
def test_bad_render_options_are_one_line(tmp_path, args, needle):
    xml = sphere_scene(tmp_path / "s.xml", DIFFUSE_PPLASTIC)
    refused(polsynth(xml, "-o", tmp_path / "ds", "--width", 16, "--height", 16, "--spp", 1, *args), needle)
