"""The built-in scenes' environment maps ship converted (scenes/envmaps): rendering needs no open3d."""

import numpy as np
import pytest

from polgs.exr import read_exr
from polsynth import assets
from polsynth import envmap as pe
from polsynth.scene import SceneError, _ensure_assets, _parse_xml

NAMES = ("o3d_park.exr", "o3d_hall.exr")


def _no_open3d(monkeypatch):
    def refuse(name):
        raise AssertionError(f"open3d's skybox {name!r} was asked for at render time")

    monkeypatch.setattr(pe, "open3d_skybox_path", refuse)


@pytest.mark.parametrize("name", NAMES)
def test_shipped_envmap_is_small_and_copied_without_open3d(tmp_path, monkeypatch, name):
    shipped = assets.SHIPPED_ENVMAPS / name
    assert shipped.is_file() and shipped.stat().st_size < 600_000
    ch = read_exr(shipped)
    assert sorted(ch) == ["B", "G", "R"] and ch["R"].shape == (256, 512)
    img = np.stack([ch[c] for c in "RGB"], -1)
    assert np.isfinite(img).all() and img.min() >= 0 and img.max() <= 100 and img.mean() > 0.05
    _no_open3d(monkeypatch)
    out = assets.make(tmp_path / "envmaps" / name)
    assert out.read_bytes() == shipped.read_bytes()


def test_builtin_scene_assets_without_open3d(tmp_path, monkeypatch):
    """A built-in scene XML copied elsewhere gets its shipped environment (and generated mesh) beside it."""
    import shutil

    _no_open3d(monkeypatch)
    shutil.copy(assets.SHIPPED_ENVMAPS.parent / "blob.xml", tmp_path / "blob.xml")
    made = _ensure_assets(_parse_xml(tmp_path / "blob.xml"), tmp_path)
    assert sorted(made) == [str(tmp_path / "envmaps" / "o3d_park.exr"), str(tmp_path / "meshes" / "blob.ply")]
    assert (tmp_path / "envmaps" / "o3d_park.exr").read_bytes() == (assets.SHIPPED_ENVMAPS / "o3d_park.exr").read_bytes()


def test_unknown_o3d_envmap_is_one_clear_error(tmp_path):
    (tmp_path / "s.xml").write_text('<scene version="3.0.0"><emitter type="envmap">'
                                    '<string name="filename" value="envmaps/o3d_nowhere.exr"/></emitter></scene>')
    with pytest.raises(SceneError, match="^o3d_nowhere.exr is not among the shipped"):
        _ensure_assets(_parse_xml(tmp_path / "s.xml"), tmp_path)


@pytest.mark.parametrize("name", NAMES)
def test_shipped_envmap_is_the_open3d_conversion(tmp_path, name):
    """The shipped file is what `convert_open3d_envmap` makes from open3d's skybox (open3d: test extra)."""
    pytest.importorskip("open3d")
    out = assets.convert_open3d_envmap(tmp_path / name)
    got, want = read_exr(out), read_exr(assets.SHIPPED_ENVMAPS / name)
    for c in "RGB":
        np.testing.assert_array_equal(got[c], want[c])
