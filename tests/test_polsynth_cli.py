"""`polsynth render` as a user meets it: end to end in a subprocess, resume, shards + finalize, and
bad input (one error line on stderr, non-zero exit, no traceback, no half-written view)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from polgs.dataset import DatasetError, load_dataset

from polsynth_helpers import DIFFUSE_PPLASTIC, run_cli, sphere_scene

ROOT = Path(__file__).resolve().parents[1]


def polsynth(*args, cwd=None):
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    return subprocess.run([sys.executable, "-m", "polsynth.cli", *map(str, args)], capture_output=True, text=True,
                          env=env, cwd=cwd)


SMALL = ("--width", 32, "--height", 24, "--spp", 4)


def test_end_to_end_subprocess_sensor_camera(tmp_path):
    """A mesh referenced by a relative path, sensor-model camera with mosaic, in a fresh process."""
    import trimesh

    (tmp_path / "scene" / "meshes").mkdir(parents=True)
    trimesh.creation.icosphere(3).export(tmp_path / "scene" / "meshes" / "ball.ply")
    xml = tmp_path / "scene" / "ball.xml"
    xml.write_text('<scene version="3.0.0"><shape type="ply"><string name="filename" value="meshes/ball.ply"/>'
                   f'{DIFFUSE_PPLASTIC}</shape><emitter type="constant"/></scene>')
    r = polsynth("render", xml, "-o", tmp_path / "ds", "--views", 2, *SMALL, "--camera", "sensor", "--bits", 8,
                 "--mosaic", "--read-noise", 1.5, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "dataset complete" in r.stderr and r.stdout == ""  # status on stderr
    ds = load_dataset(tmp_path / "ds")
    assert len(ds) == 2 and ds.width == 32 and ds.height == 24
    assert ds.meta["camera_model"]["type"] == "sensor" and ds.meta["camera_model"]["bits"] == 8
    raw = ds.png(0, "mosaic")
    assert raw.shape == (24, 32) and raw.dtype == np.uint8
    pol = ds.image(0, "polarizer")
    assert pol.shape == (24, 32, 12) and np.all(pol == np.round(pol)) and pol.max() <= 255
    s = ds.stokes(0)
    assert (s[3] == 0).all() and s[0].max() > 0.1
    assert (tmp_path / "ds" / "preview" / "0000_aop.png").is_file()


def test_resume_skips_done_views_and_redoes_a_missing_marker(tmp_path, capsys):
    xml = sphere_scene(tmp_path / "s.xml", DIFFUSE_PPLASTIC)
    out = tmp_path / "ds"
    assert run_cli("render", xml, "-o", out, "--views", 3, *SMALL) == 0
    stamps = {p.name: p.stat().st_mtime_ns for p in (out / "stokes").glob("*.exr")}
    assert len(stamps) == 3
    capsys.readouterr()
    assert run_cli("render", xml, "-o", out, "--views", 3, *SMALL) == 0
    assert "rendering 0 of views 0:3 (3 already done)" in capsys.readouterr().err
    assert stamps == {p.name: p.stat().st_mtime_ns for p in (out / "stokes").glob("*.exr")}
    (out / "views" / "0001.json").unlink()  # as if the run died after the images, before the marker
    assert run_cli("render", xml, "-o", out, "--views", 3, *SMALL) == 0
    now = {p.name: p.stat().st_mtime_ns for p in (out / "stokes").glob("*.exr")}
    assert now["0000.exr"] == stamps["0000.exr"] and now["0002.exr"] == stamps["0002.exr"]
    assert now["0001.exr"] != stamps["0001.exr"]
    assert len(load_dataset(out)) == 3
    # other settings into the same folder are refused (the folder, not the command line: exit status 1)
    assert run_cli("render", xml, "-o", out, "--views", 3, "--width", 32, "--height", 24, "--spp", 8) == 1
    assert "other settings (spp)" in capsys.readouterr().err


def test_shards_then_finalize(tmp_path, capsys):
    xml = sphere_scene(tmp_path / "s.xml", DIFFUSE_PPLASTIC)
    out = tmp_path / "ds"
    assert run_cli("render", xml, "-o", out, "--views", 4, *SMALL, "--views-range", "2:4") == 0
    assert "2 of 4 views remain" in capsys.readouterr().err
    assert not (out / "dataset.json").exists()
    with pytest.raises(DatasetError, match="interrupted or sharded"):
        load_dataset(out)
    assert run_cli("render", xml, "-o", out, "--views", 4, *SMALL, "--views-range", "0:2") == 0
    assert "dataset complete" in capsys.readouterr().err
    ds = load_dataset(out)
    assert [v.name for v in ds.views] == ["0000", "0001", "0002", "0003"]
    cams = np.load(out / "cameras.npz")
    assert len([k for k in cams.files if k.startswith("world_mat_")]) == 4


def _bad(tmp_path):
    (tmp_path / "bad.xml").write_text("<scene version='3.0.0'><shape type='sphere'></scene>")
    (tmp_path / "unknown.xml").write_text("<scene version='3.0.0'><shape type='sphere'><bsdf type='nosuchbsdf'/>"
                                          "</shape></scene>")
    (tmp_path / "empty.xml").write_text("<scene version='3.0.0'><emitter type='constant'/></scene>")
    (tmp_path / "nomesh.xml").write_text("<scene version='3.0.0'><shape type='ply'><string name='filename' "
                                         "value='meshes/missing.ply'/></shape></scene>")
    ok = sphere_scene(tmp_path / "ok.xml", DIFFUSE_PPLASTIC)
    (tmp_path / "afile").write_text("")
    return {
        "missing": ([tmp_path / "nope.xml", "-o", tmp_path / "o1"], "not found"),
        "malformed": ([tmp_path / "bad.xml", "-o", tmp_path / "o2"], "malformed"),
        "unknown_plugin": ([tmp_path / "unknown.xml", "-o", tmp_path / "o3"], "nosuchbsdf"),
        "no_shapes": ([tmp_path / "empty.xml", "-o", tmp_path / "o4"], "no shapes"),
        "missing_mesh": ([tmp_path / "nomesh.xml", "-o", tmp_path / "o5"], "missing.ply"),
        "unwritable": ([ok, "-o", tmp_path / "afile" / "sub"], "cannot write"),
        "bad_variant": ([ok, "-o", tmp_path / "o6", "--variant", "scalar_rgb"], "not polarized"),
        "bad_range": ([ok, "-o", tmp_path / "o7", "--views", 2, "--views-range", "1:5"], "outside"),
        "scalar_variant": ([ok, "-o", tmp_path / "o8", "--variant", "scalar_spectral_polarized"],
                           "'scalar_spectral_polarized' is a scalar variant; polsynth renders with a JIT one: "),
    }


@pytest.mark.parametrize("case", ["missing", "malformed", "unknown_plugin", "no_shapes", "missing_mesh",
                                  "unwritable", "bad_variant", "bad_range", "scalar_variant"])
def test_bad_input_one_line(tmp_path, case, capsys):
    args, needle = _bad(tmp_path)[case]
    rc = run_cli("render", *args, *SMALL)
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc != 0
    assert len(lines) == 1 and lines[0].startswith("polsynth: error:"), err
    assert needle in lines[0] and "Traceback" not in err
    out = Path(args[2])
    assert not (out / "views").is_dir() or not list((out / "views").glob("*.json"))


def test_bad_input_in_a_subprocess(tmp_path):
    """The same guarantee for the real process (argparse errors included); bad input exits 1, bad options 2."""
    cases = _bad(tmp_path)
    for case, rc in (("malformed", 1), ("unknown_plugin", 1), ("bad_range", 2)):
        r = polsynth("render", *cases[case][0], *SMALL)
        lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
        assert r.returncode == rc and len(lines) == 1 and "Traceback" not in r.stderr, (case, r.stderr)
    r = polsynth("render", tmp_path / "ok.xml", "-o", tmp_path / "o", "--spp", "many")
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 2 and len(lines) == 1 and "--spp" in lines[0]


def test_layout_nersp_export_reads_back(tmp_path):
    """--layout nersp writes NeRSP's layout beside the dataset; our reader gets the same Stokes back."""
    from polgs.interop import read_nersp

    xml = tmp_path / "ball.xml"
    xml.write_text('<scene version="3.0.0"><shape type="sphere">' + DIFFUSE_PPLASTIC +
                   '</shape><emitter type="constant"/></scene>')
    r = polsynth("render", xml, "-o", tmp_path / "ds", "--views", 2, *SMALL, "--layout", "nersp")
    assert r.returncode == 0, r.stderr
    ds = load_dataset(tmp_path / "ds")
    back = read_nersp(tmp_path / "ds" / "nersp")
    assert len(back.views) == 2
    for i in range(2):
        np.testing.assert_array_equal(back.mask(i), ds.mask(i))
        m = ds.mask(i)
        np.testing.assert_allclose(back.stokes(i)[:3][:, m], ds.stokes(i)[:3][:, m], atol=1e-4)
        np.testing.assert_allclose(back.views[i].camera.w2c, ds.views[i].camera.w2c, atol=1e-6)


def test_mono_variant_renders_one_channel_and_a_mono_mosaic(tmp_path, capsys):
    """`--variant llvm_ad_mono_polarized` (issue 22): one-channel Stokes (S0.Y .. S3.Y) that agree with the
    spectral render of the same grey scene, and with `--camera sensor --mosaic` the 12-bit mono mosaic
    whose 2x2 cells hold the polarizer images at 90, 45 / 135, 0 (Sony IMX250MZR)."""
    xml = sphere_scene(tmp_path / "s.xml", DIFFUSE_PPLASTIC)
    common = ("--views", 2, *SMALL, "--spp", 16)
    assert run_cli("render", xml, "-o", tmp_path / "rgb", *common) == 0
    assert run_cli("render", xml, "-o", tmp_path / "mono", *common, "--variant", "llvm_ad_mono_polarized") == 0
    assert run_cli("render", xml, "-o", tmp_path / "cam", *common, "--variant", "llvm_ad_mono_polarized",
                   "--camera", "sensor", "--mosaic") == 0
    capsys.readouterr()
    rgb, mono, cam = (load_dataset(tmp_path / n) for n in ("rgb", "mono", "cam"))
    assert mono.colors == ("Y",) and cam.colors == ("Y",) and rgb.colors == ("R", "G", "B")
    s_mono, s_rgb = mono.stokes(0), rgb.stokes(0)
    assert s_mono.shape == (4, 24, 32, 1) and s_rgb.shape == (4, 24, 32, 3)
    m = mono.mask(0)
    assert m.sum() > 100 and s_mono[0][m].mean() > 0.1
    # a grey BSDF under a white constant emitter: the mono intensity is the spectral render's grey
    assert abs(s_mono[0][m].mean() - s_rgb[0][m].mean()) < 0.03 * s_rgb[0][m].mean()
    from polgs.exr import read_exr

    raw, pol = cam.png(0, "mosaic"), read_exr(tmp_path / "cam" / "polarizer" / "0000.exr")
    assert raw.shape == (24, 32) and raw.dtype == np.uint16 and raw.max() <= 4095 and raw.max() > 100
    assert sorted(pol) == ["I0.Y", "I135.Y", "I45.Y", "I90.Y"]
    for (dy, dx), a in (((0, 0), 90), ((0, 1), 45), ((1, 0), 135), ((1, 1), 0)):
        np.testing.assert_array_equal(raw[dy::2, dx::2], pol[f"I{a}.Y"][dy::2, dx::2])
    assert cam.stokes(0).shape == (4, 24, 32, 1) and (cam.stokes(0)[3] == 0).all()
