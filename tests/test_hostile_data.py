"""Hostile datasets (issue 23, the dataset side): names that are paths, files swapped after the render, bad
values that used to fall back silently, damaged foreign files and bench/suite records, a full disk during
eval and render, views of mixed sizes. Every case through the command line (a subprocess, or `main` in
process where the fault cannot be provoked otherwise): one line naming the file and the key or name, the
right exit status, nothing written outside the folders the command owns. docs/guarantees.md lists them.
Small data: the analytic sphere at 32², 4 views; fits of 0 iterations (the initialization's outputs).
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from analytic_scene import make_sphere_dataset
from test_cli_io import one_line_error, polgs

FIT0 = ["--iterations", "0", "--n-init", "500", "--hull-grid", "32", "--env-resolution", "8", "--mesh", "none",
        "--quiet"]
TRAVERSALS = ["../../x", "sub/dir", ".."]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """A: the sphere; B: other cameras (its files differ from A's); M: views of 32² and 48²."""
    root = tmp_path_factory.mktemp("hostile")
    make_sphere_dataset(root / "A", n_views=4, size=32)
    make_sphere_dataset(root / "B", n_views=4, size=32, seed=1)
    make_sphere_dataset(root / "M", n_views=4, sizes=[32, 48, 32, 48])
    return root


@pytest.fixture(scope="module")
def run_a(data):
    r = polgs("fit", data / "A", "-o", data / "run_a", *FIT0)
    assert r.returncode == 0, r.stderr
    return data / "run_a"


def files_under(root: Path, *skip: Path) -> set[Path]:
    """Every file below `root`, except those below the folders `skip`."""
    return {p for p in root.rglob("*") if p.is_file() and not any(p.is_relative_to(s) for s in skip)}


def edit_json(path: Path, change) -> None:
    d = json.loads(path.read_text())
    change(d)
    path.write_text(json.dumps(d))


def copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def nersp_copy(data: Path, tmp_path: Path) -> Path:
    out = tmp_path / "nersp"
    r = polgs("convert", data / "A", out, "--to", "nersp")
    assert r.returncode == 0, r.stderr
    return out


# ------------------------------------------------------------------------------ 1. names are file paths
@pytest.mark.parametrize("name", TRAVERSALS)
def test_a_view_name_that_is_a_path_is_refused_by_fit_eval_and_convert(data, run_a, tmp_path, name):
    ds = copy(data / "A", tmp_path / "a" / "b" / "ds")
    edit_json(ds / "dataset.json", lambda d: d["views"][1].update(name=name))
    before = files_under(tmp_path)
    want = (str(ds / "dataset.json"), f"view name {name!r}", "not a safe file name")
    one_line_error(polgs("fit", ds, "-o", tmp_path / "run", *FIT0), 1, *want)
    one_line_error(polgs("eval", run_a, "--gt", ds), 1, *want)
    one_line_error(polgs("convert", ds, tmp_path / "conv", "--to", "polgs"), 1, *want)
    assert files_under(tmp_path, tmp_path / "run") == before  # nothing written outside the run folder
    assert not (tmp_path / "conv").exists() and not list((tmp_path / "run").rglob("*.exr"))


@pytest.mark.parametrize("rel", ["../../victim/stokes/001.exr", "/etc/passwd", "stokes/../../x.exr"])
def test_a_file_path_leaving_the_dataset_is_refused(data, tmp_path, rel):
    ds = copy(data / "A", tmp_path / "ds")
    edit_json(ds / "dataset.json", lambda d: d["views"][1]["files"].update(stokes=rel))
    one_line_error(polgs("fit", ds, "-o", tmp_path / "run", *FIT0), 1, str(ds / "dataset.json"), "view 001",
                   "files['stokes']", repr(rel))
    edit_json(ds / "dataset.json", lambda d: (d["views"][1]["files"].update(stokes="stokes/001.exr"),
                                               d.update(mesh="../mesh.ply")))
    one_line_error(polgs("fit", ds, "-o", tmp_path / "run2", *FIT0), 1, str(ds / "dataset.json"), "key 'mesh'")


def test_the_dataset_writer_refuses_a_path_as_view_name(tmp_path):
    """The writer (`polgs convert --to polgs`, polsynth) checks the name before it writes any file."""
    from polgs.camera import Camera, intrinsics_from_fov, look_at
    from polgs.dataset import DatasetError, DatasetWriter

    w = DatasetWriter(tmp_path / "a" / "ds")
    cam = Camera(intrinsics_from_fov(8, 8, 40), look_at([0, -3, 0], [0, 0, 0]), 8, 8)
    for name in TRAVERSALS:
        with pytest.raises(DatasetError, match="not a safe file name"):
            w.write_view(name, cam, np.zeros((4, 8, 8, 3)), np.ones((8, 8), bool))
    with pytest.raises(DatasetError, match="image kind"):
        w.write_view("000", cam, np.zeros((4, 8, 8, 3)), np.ones((8, 8), bool), pngs={"../k": np.zeros((8, 8), np.uint8)})
    assert files_under(tmp_path) == set()


def test_foreign_readers_refuse_unsafe_view_names(data, tmp_path):
    """NeRSP and raw name views by their files' stems: a Windows traversal or '..' is refused naming the file;
    PANDORA's are NN digits by its pattern; MemoryDataset checks every reader's names as a backstop."""
    from polgs.camera import Camera, intrinsics_from_fov, look_at
    from polgs.dataset import DatasetError
    from polgs.interop.codecs import write_png
    from polgs.interop.memory import MemoryDataset, MemoryView
    from polgs.interop.raw import DEFAULT_PATTERN, mosaic

    nersp = nersp_copy(data, tmp_path)
    bad = "a\\..\\..\\x"  # a Windows traversal (a leading "." would make it a hidden file, left out)
    for k in range(3):
        os.rename(nersp / f"s{k}" / "0001.npy", nersp / f"s{k}" / f"{bad}.npy")
    one_line_error(polgs("fit", nersp, "-o", tmp_path / "run", *FIT0), 1, str(nersp / "s0" / f"{bad}.npy"),
                   "view name", "path separator")

    raw = tmp_path / "raw"
    (raw / "raw").mkdir(parents=True)
    imgs = {a: np.full((8, 12), 0.3 + a / 500) for a in (0.0, 45.0, 90.0, 135.0)}
    for name in ("0000.png", "...png"):  # the file '...png' stands for the view '..'
        write_png(raw / "raw" / name, np.round(mosaic(imgs, DEFAULT_PATTERN) * 255).astype(np.uint8))
    K4 = np.eye(4)
    cams = [Camera(intrinsics_from_fov(12, 8, 40.0), look_at([0, -3.0, z], [0, 0, 0]), 12, 8) for z in (0, 1)]
    K4[:3, :3] = cams[0].K
    np.savez(raw / "cameras.npz", world_mat_0=K4 @ cams[0].w2c, world_mat_1=K4 @ cams[1].w2c)
    one_line_error(polgs("fit", raw, "-o", tmp_path / "run_raw", *FIT0), 1, str(raw / "raw" / "...png"),
                   "view name '..'")

    with pytest.raises(DatasetError, match=r"view name '\.\./x' is not a safe file name"):
        MemoryDataset(views=[MemoryView(name="../x", camera=cams[0])], root=tmp_path)


@pytest.mark.parametrize("case, needle", [
    (lambda e: e.update(name="../../x"), "entries[0].name '../../x'"),
    (lambda e: e.update(dataset="../victim"), "entries[0].dataset '../victim'"),
    (lambda e: e.pop("name"), "entries[0] lacks key 'name'"),
])
def test_a_manifest_entry_with_a_bad_name_is_refused_by_bench_and_suite(tmp_path, case, needle):
    from polgs.manifest import MANIFEST_FORMAT

    root = tmp_path / "suite"
    root.mkdir()
    entry = {"name": "blob", "dataset": "blob"}
    case(entry)
    (root / "manifest.json").write_text(json.dumps({"format": MANIFEST_FORMAT, "entries": [entry]}))
    one_line_error(polgs("bench", root, "--iterations", "0"), 1, str(root / "manifest.json"), needle)
    assert files_under(tmp_path) == {root / "manifest.json"}  # no bench folder, no run


def test_a_manifest_whose_entries_are_no_list_is_refused(tmp_path, capsys):
    from polgs.manifest import MANIFEST_FORMAT
    from polsynth.cli import main

    from test_suite import write_suite

    root = tmp_path / "out"
    root.mkdir()
    (root / "manifest.json").write_text(json.dumps({"format": MANIFEST_FORMAT, "entries": 5}))
    one_line_error(polgs("bench", root), 1, str(root / "manifest.json"), "key 'entries' must be a list")
    suite = write_suite(tmp_path, "[rig]\nviews = 2\n[[scenes]]\nxml = 'scene.xml'\n")
    (tmp_path / "scene.xml").write_text('<scene version="3.0.0"><shape type="sphere"/></scene>')
    assert main(["suite", str(suite), "-o", str(root), "--dry-run"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "manifest.json: key 'entries' must be a list" in err and "Traceback" not in err


def test_a_suite_scene_referencing_files_above_it_copies_them_inside(tmp_path):
    """A scene XML's relative reference '../../m.ply' is read from there, but its copy lands under
    OUT/_scenes/files/<scene>/, with '..' spelled '_up'."""
    from polsynth.suite import expand

    from test_suite import write_suite

    (tmp_path / "s" / "t").mkdir(parents=True)
    (tmp_path / "m.ply").write_bytes(b"ply\n")  # copied, not parsed
    (tmp_path / "s" / "t" / "scene.xml").write_text(
        '<scene version="3.0.0"><shape type="ply"><string name="filename" value="../../m.ply"/></shape></scene>')
    suite = write_suite(tmp_path / "s" / "t", "[rig]\nviews = 2\n[[scenes]]\nxml = 'scene.xml'\n")
    out = tmp_path / "out"
    _, entries = expand(suite, out)
    assert entries[0].files == ["files/scene/_up/_up/m.ply"]
    assert (out / "_scenes" / "files" / "scene" / "_up" / "_up" / "m.ply").is_file()
    assert files_under(tmp_path, out, tmp_path / "s") == {tmp_path / "m.ply"}


# -------------------------------------------------------------------------- 2. integrity checked on read
def other_mask(src: Path, dst: Path) -> None:
    """A valid mask PNG other than `src` (the sphere's silhouette is the same from every camera of A and B)."""
    from PIL import Image

    with Image.open(src) as im:
        m = np.asarray(im).copy()
    m[: m.shape[0] // 2] = 0
    Image.fromarray(m).save(dst)


def scaled_exr(src: Path, dst: Path, factor: float) -> None:
    from polgs.exr import read_exr, write_exr

    write_exr(dst, {k: v * factor for k, v in read_exr(src).items()})


@pytest.mark.parametrize("rel", ["stokes/001.exr", "masks/001.png"])
def test_a_swapped_stokes_or_mask_is_refused_and_no_verify_reads_it(data, tmp_path, rel):
    ds = copy(data / "A", tmp_path / "ds")
    if rel.startswith("stokes"):
        shutil.copy(data / "B" / rel, ds / rel)  # another scene's file: a valid image, another hash
    else:
        other_mask(data / "A" / rel, ds / rel)
    one_line_error(polgs("fit", ds, "-o", tmp_path / "run", *FIT0), 1, str(ds / rel),
                   "is not the file recorded in views/001.json", "--no-verify")
    r = polgs("fit", ds, "-o", tmp_path / "run2", *FIT0, "--no-verify")
    assert r.returncode == 0, r.stderr


def test_eval_refuses_swapped_gt_normals_depth_or_mesh(data, run_a, tmp_path):
    gt = copy(data / "A", tmp_path / "gt")
    r = polgs("eval", run_a, "--gt", gt, "--points", "200")
    assert r.returncode == 0, r.stderr
    shutil.copy(data / "B" / "normals" / "002.exr", gt / "normals" / "002.exr")
    one_line_error(polgs("eval", run_a, "--gt", gt), 1, str(gt / "normals" / "002.exr"), "is not the file recorded")
    # unchecked (or with the markers rewritten to match), the run's fingerprint of its GT still refuses it
    one_line_error(polgs("eval", run_a, "--gt", gt, "--no-verify"), 1, "was fitted on another dataset",
                   "other GT normals (view 002)")
    shutil.copy(data / "A" / "normals" / "002.exr", gt / "normals" / "002.exr")
    scaled_exr(data / "A" / "depth" / "003.exr", gt / "depth" / "003.exr", 1.1)  # (B's equals A's: a sphere)
    one_line_error(polgs("eval", run_a, "--gt", gt, "--no-verify"), 1, "other GT depth (view 003)")
    shutil.copy(data / "A" / "depth" / "003.exr", gt / "depth" / "003.exr")
    import trimesh

    trimesh.creation.icosphere(subdivisions=2, radius=0.5).export(gt / "mesh.ply")
    one_line_error(polgs("eval", run_a, "--gt", gt), 1, "was fitted on another dataset", "another GT mesh.ply")


def test_a_missing_marker_is_refused_unless_no_verify(data, tmp_path):
    ds = copy(data / "A", tmp_path / "ds")
    (ds / "views" / "002.json").unlink()
    one_line_error(polgs("fit", ds, "-o", tmp_path / "run", *FIT0), 1, str(ds / "views" / "002.json"), "missing")
    assert polgs("fit", ds, "-o", tmp_path / "run2", *FIT0, "--no-verify").returncode == 0


# ---------------------------------------------------------------------- 3. bad values, damaged files
@pytest.mark.parametrize("change, needle", [
    (lambda d: d.update(material=[1, 2]), "key 'material' must be an object"),
    (lambda d: d.update(material={"ior": "abc"}), "key 'material.ior' must be a number in (1, 10]"),
    (lambda d: d.update(material={"ior": 0.5}), "key 'material.ior' must be a number in (1, 10], got 0.5"),
    (lambda d: d.update(colors=5), "key 'colors' must be a list of distinct channel names"),
    (lambda d: d.update(colors=["R", "R", "B"]), "key 'colors' must be a list of distinct channel names"),
    (lambda d: d.update(width=64, height=64), "key 'width' is 64, but the first view (000) is 32x32"),
])
def test_bad_dataset_json_values_are_one_line_naming_the_key(data, tmp_path, change, needle):
    ds = copy(data / "A", tmp_path / "ds")
    edit_json(ds / "dataset.json", change)
    one_line_error(polgs("fit", ds, "-o", tmp_path / "run", *FIT0), 1, str(ds / "dataset.json"), needle)


def test_stokes_frame_on_a_polgs_dataset_is_a_usage_error(data, tmp_path):
    one_line_error(polgs("fit", data / "A", "-o", tmp_path / "run", *FIT0, "--stokes-frame", "camera"), 2,
                   "--stokes-frame camera", "is a polgs dataset", "nersp and pandora")
    one_line_error(polgs("convert", data / "A", tmp_path / "c", "--to", "nersp", "--stokes-frame", "camera"), 2,
                   "--stokes-frame camera")


@pytest.mark.parametrize("case", ["empty_npy", "garbage_npy", "garbage_cameras", "cameras_of_strings"])
def test_damaged_nersp_files_are_one_line_naming_the_file(data, tmp_path, case):
    nersp = nersp_copy(data, tmp_path)
    if case == "empty_npy":
        target, needle = nersp / "s1" / "0001.npy", "is not a readable .npy array (empty file)"
        target.write_bytes(b"")
    elif case == "garbage_npy":
        target, needle = nersp / "s1" / "0001.npy", "is not a readable .npy array"
        target.write_bytes(b"\x93NUMPY garbage" + os.urandom(64))
    elif case == "garbage_cameras":
        target, needle = nersp / "cameras.npz", "is not a readable .npz camera file"
        target.write_bytes(b"PK\x03\x04" + os.urandom(100))
    else:
        target, needle = nersp / "cameras.npz", "world_mat_0 holds <U1 values, expected numbers"
        np.savez(target, world_mat_0=np.array(["a"]))
    one_line_error(polgs("fit", nersp, "-o", tmp_path / "run", *FIT0), 1, str(target), needle)


@pytest.mark.parametrize("case", ["bench_json_garbage", "bench_json_list", "bench_json_options", "record_garbage",
                                  "record_status"])
def test_damaged_bench_files_are_one_line_naming_the_file(data, tmp_path, case):
    root = tmp_path / "root"
    shutil.copytree(data / "A", root / "A")
    bench = tmp_path / "bench"
    pin, rec = bench / "bench.json", bench / "runs" / "A" / "bench_record.json"
    if case.startswith("record"):  # a valid pin (the first run writes it), then the damaged record
        rec.parent.mkdir(parents=True)
        rec.write_text("{not json" if case == "record_garbage" else json.dumps({"status": 5}))
        target = rec
    else:
        pin.parent.mkdir(parents=True)
        pin.write_text({"bench_json_garbage": "\x00garbage", "bench_json_list": "[1, 2]",
                        "bench_json_options": json.dumps({"fit_options": 5})}[case])
        target = pin
    needle = {"bench_json_garbage": "is not valid JSON", "bench_json_list": "must hold a JSON object, got a list",
              "bench_json_options": "key 'fit_options' must be an object", "record_garbage": "is not valid JSON",
              "record_status": "key 'status' must be a string"}[case]
    one_line_error(polgs("bench", root, "-o", bench, "--iterations", "0"), 1, str(target), needle)


# ------------------------------------------------------------------ 10. full disk, views of mixed sizes
def _full_disk_pngs(monkeypatch):
    """PIL writes every PNG to /dev/full (a real ENOSPC from the kernel, raised without a file name), after
    creating the target as a real write would: the 0-byte file a failed write leaves."""
    from PIL import Image

    save = Image.Image.save

    def full(self, fp, *a, **kw):
        Path(fp).write_bytes(b"")
        with open("/dev/full", "wb", buffering=0) as f:  # a file object: PIL never removes a path it got
            return save(self, f, *a, **{"format": "PNG", **kw})

    monkeypatch.setattr(Image.Image, "save", full)


def test_full_disk_during_eval_names_the_file_and_leaves_no_empty_png(data, run_a, tmp_path, monkeypatch, capsys):
    from polgs import cli

    run = copy(run_a, tmp_path / "run")
    shutil.rmtree(run / "eval", ignore_errors=True)
    monkeypatch.delenv("POLGS_DEBUG", raising=False)
    _full_disk_pngs(monkeypatch)
    assert cli.main(["eval", str(run), "--gt", str(data / "A"), "--points", "200"]) == 1
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "internal error" not in err, err
    assert f"{run / 'eval' / '000_normal_err.png'}: No space left on device" in err
    assert list((run / "eval").iterdir()) == []  # neither the 0-byte PNG nor a temporary sibling


def test_full_disk_during_render_is_a_failure_naming_the_file(tmp_path, monkeypatch, capsys):
    """OpenEXR reports a failed write as RuntimeError: polsynth render calls it a full disk, not an internal
    error (the EXR is written to /dev/full, a real ENOSPC)."""
    import polgs.exr as exr
    from polsynth.cli import main

    real = exr.OpenEXR

    class FullFile:
        def __init__(self, *a, **kw):
            self._f = real.File(*a, **kw)

        def write(self, path):
            Path(path).write_bytes(b"")
            # OpenEXR buffers a small image past its unchecked close: a 256² one fails for real
            big = {"Z": np.random.default_rng(0).random((256, 256), np.float32)}
            real.File({"compression": real.ZIP_COMPRESSION, "type": real.scanlineimage}, big).write("/dev/full")

        def __getattr__(self, name):
            return getattr(self._f, name)

    class Shim:
        def __getattr__(self, name):
            return FullFile if name == "File" else getattr(real, name)

    monkeypatch.setattr(exr, "OpenEXR", Shim())
    monkeypatch.delenv("POLSYNTH_DEBUG", raising=False)
    scene = tmp_path / "s.xml"
    scene.write_text('<scene version="3.0.0"><shape type="sphere"/><emitter type="constant"/></scene>')
    out = tmp_path / "out"
    assert main(["render", str(scene), "-o", str(out), "--views", "2", "--width", "8", "--height", "8",
                 "--spp", "1"]) == 1
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "internal error" not in err and "No space left on device" in err and "twice its size" in err, err
    assert str(out / "stokes" / "0000.exr") in err
    assert not list((out / "stokes").iterdir())


def test_eval_of_views_of_mixed_sizes_writes_the_summary(data, tmp_path):
    run = tmp_path / "run"
    r = polgs("fit", data / "M", "-o", run, *FIT0)
    assert r.returncode == 0, r.stderr
    r = polgs("eval", run, "--gt", data / "M", "--points", "200")
    assert r.returncode == 0, r.stderr
    m = json.loads((run / "metrics.json").read_text())
    assert m["views"] == 4 and 0 <= m["normal_mae_deg"] <= 90
    assert (run / "eval" / "summary.html").is_file()
    from PIL import Image

    with Image.open(run / "eval" / "summary.png") as im:  # rows of 32² and 48² tiles, padded to one width
        assert im.size == (3 * 48, 2 * 32 + 2 * 48)
