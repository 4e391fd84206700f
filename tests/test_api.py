"""The library calls under the commands (polsynth/pipeline.py, polgs/api.py): their typed errors at the
function level (bad scene, bad setting, bad dataset, a run not fitted), nothing written when they refuse,
and a sharded render through render_dataset. The whole chain (render, fit, evaluate) runs in
tests/test_readme_example.py, the README's own example."""

import json
import shutil
import sys
from pathlib import Path

import pytest

import polsynth
from polgs import api as polgs
from polgs.commandline import UsageError
from polsynth.scene import SceneError
from polsynth_helpers import DIFFUSE_PPLASTIC, sphere_scene

TINY = dict(views=2, width=16, height=16, spp=4)


def test_import_is_cheap_and_polsynth_exports_the_call():
    """`import polgs, polsynth` loads neither Dr.Jit nor Mitsuba; polsynth.render_dataset is the pipeline's."""
    import subprocess

    code = ("import sys, polgs, polsynth; assert 'drjit' not in sys.modules and 'mitsuba' not in sys.modules; "
            "print(polsynth.render_dataset.__module__, polsynth.RenderSettings.__module__)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       cwd=Path(__file__).resolve().parents[1])
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["polsynth.pipeline", "polsynth.pipeline"]
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        polsynth.nope  # noqa: B018


def test_render_missing_scene_is_a_scene_error_and_writes_nothing(tmp_path):
    with pytest.raises(SceneError, match="none.xml") as e:
        polsynth.render_dataset(tmp_path / "none.xml", tmp_path / "out", polsynth.RenderSettings(**TINY))
    assert isinstance(e.value, polsynth.RenderError)
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("bad, flag", [({"spp": 0}, "--spp"), ({"width": 1}, "--width"),
                                       ({"elevation": "10"}, "--elevation"), ({"views": 0}, "--views"),
                                       ({"mosaic": True}, "--mosaic"), ({"views_range": (1, 5)}, "--views-range"),
                                       ({"layout": "idr"}, "--layout")])
def test_render_bad_setting_is_a_settings_error_and_writes_nothing(tmp_path, bad, flag):
    xml = sphere_scene(tmp_path / "s.xml", DIFFUSE_PPLASTIC)
    with pytest.raises(polsynth.SettingsError, match=flag) as e:
        polsynth.render_dataset(xml, tmp_path / "out", polsynth.RenderSettings(**{**TINY, **bad}))
    assert isinstance(e.value, polsynth.RenderError) and isinstance(e.value, UsageError)  # the CLI exits 2
    assert not (tmp_path / "out").exists()


def test_render_shards_then_a_folder_of_other_settings_is_refused(tmp_path):
    xml = sphere_scene(tmp_path / "s.xml", DIFFUSE_PPLASTIC)
    lines = []
    first = polsynth.render_dataset(xml, tmp_path / "out", polsynth.RenderSettings(**TINY, views_range=(0, 1)),
                                    log=lines.append)
    assert (first.complete, first.views_done, first.rendered, first.n_views) == (False, 1, 1, 2)
    assert any("1 of 2 views remain" in ln for ln in lines) and not (tmp_path / "out" / "dataset.json").exists()
    rest = polsynth.render_dataset(xml, tmp_path / "out", polsynth.RenderSettings(**TINY))
    assert rest.complete and rest.rendered == 1 and len(rest.dataset.views) == 2
    assert json.loads((tmp_path / "out" / "polsynth.json").read_text())["elevation"] == "-10:60"
    before = sorted(p.name for p in (tmp_path / "out").iterdir())
    with pytest.raises(polsynth.RenderError, match=r"other settings \(spp\)"):
        polsynth.render_dataset(xml, tmp_path / "out", polsynth.RenderSettings(**{**TINY, "spp": 8}))
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == before


def test_render_into_a_foreign_folder_is_refused(tmp_path):
    xml = sphere_scene(tmp_path / "s.xml", DIFFUSE_PPLASTIC)
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "notes.txt").write_text("mine")
    with pytest.raises(polsynth.RenderError, match="not a polsynth render"):
        polsynth.render_dataset(xml, tmp_path / "out", polsynth.RenderSettings(**TINY))
    assert [p.name for p in (tmp_path / "out").iterdir()] == ["notes.txt"]


def test_fit_missing_dataset_is_a_dataset_error_and_makes_no_run_folder(tmp_path):
    with pytest.raises(polgs.DatasetError, match="no dataset folder at"):
        polgs.fit(tmp_path / "none", tmp_path / "run", polgs.replace(polgs.FitConfig(), iterations=1, mesh="none"))
    assert not (tmp_path / "run").exists()


def test_fit_bad_dataset_names_the_file(tmp_path, sphere_dir):
    ds = tmp_path / "ds"
    shutil.copytree(sphere_dir, ds)
    (ds / "dataset.json").write_text("{not json")
    with pytest.raises(polgs.DatasetError, match="dataset.json"):
        polgs.fit(ds, tmp_path / "run", polgs.replace(polgs.FitConfig(), iterations=1, mesh="none"))
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("cfg, run, kw, match", [
    ({"n_init": 3}, {}, {}, "--n-init"),
    ({}, {"threads": -1}, {}, "--threads"),
    ({}, {"resume": True}, {"force": True}, "--resume and --force contradict"),
    ({}, {}, {"stokes_frame": "camera"}, "--stokes-frame"),
])
def test_fit_bad_settings_are_settings_errors(tmp_path, sphere_dir, cfg, run, kw, match):
    config = polgs.replace(polgs.FitConfig(), mesh="none", **cfg)
    with pytest.raises(polgs.SettingsError, match=match):
        polgs.fit(sphere_dir, tmp_path / "run", config, polgs.RunSettings(**run), **kw)
    assert not (tmp_path / "run").exists()


def test_fit_of_an_opened_dataset_refuses_layout_options(tmp_path, sphere):
    with pytest.raises(polgs.SettingsError, match="opened dataset"):
        polgs.fit(sphere, tmp_path / "run", polgs.replace(polgs.FitConfig(), mesh="none"), format="polgs")


def test_evaluate_refuses_a_folder_that_is_no_finished_run(tmp_path, sphere_dir):
    (tmp_path / "run").mkdir()
    with pytest.raises(polgs.RunError, match="run.json: it is not the output folder"):
        polgs.evaluate(tmp_path / "run", sphere_dir)
    with pytest.raises(polgs.SettingsError, match="--points must be at least 1"):
        polgs.evaluate(tmp_path / "run", sphere_dir, points=0)
    with pytest.raises(polgs.DatasetError, match="none"):
        polgs.evaluate(tmp_path / "run", tmp_path / "none")
    assert list((tmp_path / "run").iterdir()) == []


def test_fit_leaves_the_callers_thread_count_and_mitsuba_reads_an_exr_after_it(tmp_path, sphere_dir):
    """A --threads 1 fit sets Dr.Jit's pool to one thread for itself; left so, the process's next Mitsuba
    EXR read (a scene's envmap) waits forever on its thread pool (Dr.Jit 1.5 / Mitsuba 3.9.1). The fit puts
    the caller's count back, so the read returns (pytest-timeout fails the test if it does not)."""
    import drjit as dr
    import numpy as np
    from polgs.cli import _parse

    mi = pytest.importorskip("mitsuba")
    dr.set_thread_count(2)  # (the autouse restore_threads puts the session's back)
    args = _parse("fit", [str(sphere_dir), "-o", str(tmp_path / "run"), "--threads", "1", "--iterations", "2",
                          "--n-init", "200", "--hull-grid", "24", "--mesh-resolution", "24"])
    polgs.fit(sphere_dir, tmp_path / "run", args.config, args.run)
    assert dr.thread_count() == 2
    mi.set_variant("scalar_rgb")
    mi.Bitmap(np.full((4, 8, 3), 0.5, np.float32)).write(str(tmp_path / "env.exr"))
    assert np.allclose(np.array(mi.Bitmap(str(tmp_path / "env.exr"))), 0.5)
