"""`polsynth suite` and `polgs bench`: suite expansion and manifest, work units on the local pool and on a
Ray cluster started by the test (ray.init(num_cpus=2)), identical outputs from both, resume after the
driver is killed, failing units retried and reported, the bench tables and skipping on rerun."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from polgs.dataset import load_dataset
from polgs.executor import Unit, run_units
from polsynth.suite import MANIFEST, SuiteError, expand, run_suite

import executor_units

ROOT = Path(__file__).resolve().parents[1]
TESTS = Path(__file__).resolve().parent

SUITE = """
name = "tiny"
seed = 3
combine = "cross"
views_per_unit = 1

[render]
width = 32
height = 32
spp = 4

[rig]
views = 2

[[scenes]]
family = "blob"
seeds = [0, 1]

[[materials]]
name = "plastic"
type = "pplastic"
diffuse = 0.4

[[environments]]
procedural = "sky"
"""
NAMES = ["blob-s0__plastic__sky", "blob-s1__plastic__sky"]


def write_suite(folder: Path, text: str = SUITE) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "suite.toml").write_text(text)
    return folder / "suite.toml"


def same_datasets(a: Path, b: Path, names=NAMES) -> None:
    for n in names:
        da, db = load_dataset(a / n), load_dataset(b / n)
        assert [v.to_json() for v in da.views] == [v.to_json() for v in db.views]
        for i in range(len(da)):
            assert np.array_equal(da.stokes(i), db.stokes(i))
            assert np.array_equal(da.mask(i), db.mask(i))
            assert np.array_equal(da.normal(i), db.normal(i))
        for f in ("mesh.ply", "envmap.exr", "cameras.npz"):
            assert (a / n / f).read_bytes() == (b / n / f).read_bytes()


@pytest.fixture(scope="module")
def local_suite(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("suite")
    suite = write_suite(tmp)
    assert run_suite(suite, tmp / "local", workers=2, progress=False) == 0
    return suite, tmp / "local"


@pytest.fixture(scope="module")
def ray_cluster():
    import ray  # the `test` extra installs it (pyproject.toml: test includes cluster)

    from polgs.executor import start_local_ray

    # i.e. ray.init(num_cpus=2), tried up to 5 times (Ray's agent start-up timeout on a loaded machine)
    start_local_ray(ray, tries=5, num_cpus=2, include_dashboard=False, log_to_driver=False,
                    runtime_env={"env_vars": {"PYTHONPATH": os.pathsep.join([str(ROOT), str(TESTS)])}})
    yield ray
    ray.shutdown()


# --- expansion ---------------------------------------------------------------------------------------

def test_expand_cross_is_deterministic_and_pins_the_settings(tmp_path):
    suite = write_suite(tmp_path, SUITE + """
[[materials]]
name = "gold"
type = "roughconductor"
metal = "Au"
alpha = 0.2
""")
    header, entries = expand(suite, tmp_path / "a")
    _, again = expand(suite, tmp_path / "b")
    assert [e.name for e in entries] == ["blob-s0__plastic__sky", "blob-s0__gold__sky", "blob-s1__plastic__sky",
                                        "blob-s1__gold__sky"]
    assert [e.to_json() for e in entries] == [e.to_json() for e in again]
    assert len({e.seed for e in entries}) == 4
    m = json.loads((tmp_path / "a" / MANIFEST).read_text())
    assert m["format"] == "polsynth-suite" and m["total"] == 4 and m["done"] == 0
    assert {e["status"] for e in m["entries"]} == {"pending"}
    e = m["entries"][1]
    assert e["material"] == {"name": "gold", "type": "roughconductor", "metal": "Au", "alpha": 0.2}
    xml = (tmp_path / "a" / e["xml"]).read_text()
    assert 'type="roughconductor"' in xml and 'value="Au"' in xml and "envmaps/sky.exr" in xml
    for f in e["files"]:
        assert (tmp_path / "a" / f).is_file()
    # seed 1 is a deformed copy of the family's base shape, seed 0 the base shape itself
    a, b = ((tmp_path / "a" / "_scenes" / "meshes" / f"blob-s{s}.ply").read_bytes() for s in (0, 1))
    assert a != b
    # the same folder with other settings for an existing entry is refused
    write_suite(tmp_path, SUITE.replace("spp = 4", "spp = 8"))
    with pytest.raises(SuiteError, match=r"blob-s0__plastic__sky was expanded with other settings \(render\)"):
        expand(suite, tmp_path / "a")


def test_list_rule_and_xml_scene_material_replaced(tmp_path):
    suite = write_suite(tmp_path, f"""
combine = "list"
[rig]
views = 3
[[scenes]]
xml = "{ROOT / 'scenes' / 'knot.xml'}"
[[materials]]
name = "mirror"
type = "conductor"
eta = 1.5
k = 0.0
[[environments]]
constant = 0.8
[[entries]]
scene = "knot"
[[entries]]
scene = "knot"
material = "mirror"
environment = "constant"
""")
    _, entries = expand(suite, tmp_path / "out")
    assert [e.name for e in entries] == ["knot", "knot__mirror__constant"]
    own = (tmp_path / "out" / "_scenes" / "knot.xml").read_text()
    assert "pplastic" in own and 'type="envmap"' in own  # the XML's own material and environment
    assert "files/knot/meshes/knot.ply" in own and (tmp_path / "out" / "_scenes" / "files/knot/meshes/knot.ply").is_file()
    rep = (tmp_path / "out" / "_scenes" / "knot__mirror__constant.xml").read_text()
    assert "pplastic" not in rep and 'type="conductor"' in rep and 'type="envmap"' not in rep
    assert rep.count('<ref id="suite_material" />') == 1 and 'type="constant"' in rep


@pytest.mark.parametrize("text, message", [
    ("[[scenes]]\nfamily = 'teapot'\n", "unknown family 'teapot'"),
    ("combine = 'zip'\n[[scenes]]\nfamily = 'blob'\n", "combine must be 'cross' or 'list'"),
    ("[[scenes]]\nfamily = 'blob'\n", "procedural: every entry with it needs a material and an environment"),
    ("[render]\nspp = 'many'\n[[scenes]]\nfamily = 'blob'\n", "spp = 'many' is not a int"),
    ("[[scenes]]\nfamily = 'blob'\n[[scenes]]\nfamily = 'blob'\n", "duplicate scene names"),
    ("this is not toml", "not valid TOML"),
])
def test_bad_suite_one_line_error(tmp_path, capsys, text, message):
    from polsynth.cli import main

    suite = write_suite(tmp_path, text)
    assert main(["suite", str(suite), "-o", str(tmp_path / "out")]) == 1  # a bad input file
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err and str(suite) in err and "Traceback" not in err


# --- executors ---------------------------------------------------------------------------------------

def test_local_executor_retries_a_failed_and_a_crashed_unit_and_reports_a_broken_one(tmp_path):
    units = [Unit("flaky", executor_units.flaky, (str(tmp_path / "f"), 1)),
             Unit("crash", executor_units.crash_once, (str(tmp_path / "c"), 2)),
             Unit("broken", executor_units.always_fails, (3,))]
    got = {}
    # one worker: units run one at a time, so the crash breaks the pool under that unit only
    outs = run_units(units, "local", workers=1, retries=1, progress=False,
                     on_result=lambda u, v: got.__setitem__(u.key, v))
    o = {x.key: x for x in outs}
    assert got == {"flaky": 1, "crash": 2}
    assert o["flaky"].ok and o["flaky"].attempts == 2 and "first attempt fails" in o["flaky"].errors[0]
    assert o["crash"].ok and o["crash"].attempts == 2 and "worker process died" in o["crash"].errors[0]
    assert not o["broken"].ok and o["broken"].attempts == 2
    assert o["broken"].errors == ["ValueError: unit 3 is broken"] * 2


def test_local_workers_are_pinned_to_their_share(tmp_path):
    got = []
    outs = run_units([Unit("t", executor_units.threads_seen)], "local", workers=1, threads=1, progress=False,
                     on_result=lambda u, v: got.append(v))
    assert outs[0].ok and got == [(1, 2, "1")]  # one CPU; Dr.Jit's pool at its floor of 2 (polgs.executor)


@pytest.mark.ray
def test_ray_executor_retries_and_reports(tmp_path, ray_cluster):
    got = {}
    outs = run_units([Unit("flaky", executor_units.flaky, (str(tmp_path / "f"), 5)),
                      Unit("broken", executor_units.always_fails, (6,))], "ray", retries=2, progress=False,
                     on_result=lambda u, v: got.__setitem__(u.key, v))
    o = {x.key: x for x in outs}
    assert got == {"flaky": 5}
    assert o["flaky"].attempts == 2 and "first attempt fails" in o["flaky"].errors[0]
    assert not o["broken"].ok and o["broken"].attempts == 3 and o["broken"].errors[-1] == "ValueError: unit 6 is broken"


# --- suites end to end -------------------------------------------------------------------------------

def test_local_suite_renders_complete_datasets(local_suite):
    suite, out = local_suite
    m = json.loads((out / MANIFEST).read_text())
    assert m["done"] == 2 and [e["status"] for e in m["entries"]] == ["done", "done"]
    for n in NAMES:
        ds = load_dataset(out / n)
        assert len(ds) == 2 and ds.width == 32 and (out / n / "mesh.ply").is_file()
        assert ds.meta["seed"] == [e for e in m["entries"] if e["name"] == n][0]["seed"]
    assert len(list((out / "_logs").glob("*].log"))) == 4  # one log per unit
    # a rerun finds everything done
    assert run_suite(suite, out, progress=False) == 0


@pytest.mark.ray
def test_ray_object_store_and_shared_fs_match_local(local_suite, ray_cluster, tmp_path):
    suite, local = local_suite
    assert run_suite(suite, tmp_path / "store", executor="ray", progress=False) == 0
    same_datasets(local, tmp_path / "store")
    assert run_suite(suite, tmp_path / "shared", executor="ray", shared_fs=True, progress=False) == 0
    same_datasets(local, tmp_path / "shared")


def test_failing_unit_is_retried_reported_and_the_rest_finishes(tmp_path, capsys):
    bad = tmp_path / "bad.xml"
    bad.write_text('<scene version="3.0.0"><shape type="no_such_shape"/><emitter type="constant"/></scene>')
    suite = write_suite(tmp_path, SUITE + f'\n[[scenes]]\nxml = "{bad}"\n').parent / "suite.toml"
    text = suite.read_text().replace('combine = "cross"', 'combine = "list"')
    text += '\n[[entries]]\nscene = "blob-s0"\nmaterial = "plastic"\nenvironment = "sky"\n[[entries]]\nscene = "bad"\n'
    suite.write_text(text)
    with pytest.raises(SuiteError, match="1 of 2 entries unfinished; 1 unit"):
        run_suite(suite, tmp_path / "out", workers=2, retries=1, views_per_unit=2)
    rep = json.loads((tmp_path / "out" / "failures.json").read_text())["failed_units"]
    assert [(r["unit"], r["attempts"]) for r in rep] == [("bad[0:2]", 2)]
    assert all("no_such_shape" in e for e in rep[0]["errors"])
    assert "FAILED bad[0:2] (attempt 1 of 2)" in capsys.readouterr().err
    m = json.loads((tmp_path / "out" / MANIFEST).read_text())
    assert {e["name"]: e["status"] for e in m["entries"]} == {"blob-s0__plastic__sky": "done", "bad": "failed"}


def test_resume_after_killing_the_driver(tmp_path):
    suite = write_suite(tmp_path, SUITE.replace("views = 2", "views = 4").replace("spp = 4", "spp = 16"))
    out = tmp_path / "out"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    cmd = [sys.executable, "-m", "polsynth.cli", "suite", str(suite), "-o", str(out), "--workers", "2"]
    p = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    markers = lambda: sorted(out.glob("*/views/*.json"))  # noqa: E731
    t0 = time.time()
    while not markers() and p.poll() is None and time.time() - t0 < 300:
        time.sleep(0.02)
    os.killpg(p.pid, signal.SIGKILL)  # the driver and its workers, as a lost machine
    p.wait()
    time.sleep(0.5)
    before = {m: m.stat().st_mtime_ns for m in markers()}
    assert 0 < len(before) < 8, "the suite should have been killed part-way"
    r = subprocess.run(cmd, env=env, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert f"{8 - len(before)} views) to render, {len(before)} views already done" in r.stderr
    assert all(m.stat().st_mtime_ns == t for m, t in before.items())  # finished views were not redone
    for n in NAMES:
        assert len(load_dataset(out / n)) == 4


# --- polgs bench ---------------------------------------------------------------------------------------

TINY_FIT = ["--iterations", "3", "--n-init", "300", "--hull-grid", "24", "--warmup", "1", "--env-resolution", "8",
            "--mesh", "none", "--points", "2000", "--log-every", "1"]


def polgs(*args):
    from polgs.cli import main

    return main([str(a) for a in args])


def test_bench_local_tables_rerun_skips_and_pins_options(local_suite, tmp_path, capsys):
    import csv

    _, out = local_suite
    bench = tmp_path / "bench"
    assert polgs("bench", out, "-o", bench, "--workers", 2, "--no-pol", *TINY_FIT) == 0
    rows = list(csv.DictReader((bench / "results.csv").open()))
    assert [r["name"] for r in rows] == NAMES and {r["status"] for r in rows} == {"done"}
    for r in rows:
        assert 0 <= float(r["normal_mae_deg"]) <= 180 and float(r["fit_seconds"]) > 0
        assert float(r["peak_rss_mb"]) > 50 and r["iterations"] == "3"
    assert json.loads((bench / "bench.json").read_text())["fit_options"]["config"]["objective"]["use_pol"] is False
    config = json.loads((bench / "runs" / NAMES[0] / "config.json").read_text())
    assert config["objective"]["use_pol"] is False and "threads" not in json.dumps(config)  # run settings apart
    md = (bench / "results.md").read_text()
    assert md.startswith("| name | status |") and NAMES[1] in md
    assert "runs/blob-s0__plastic__sky/eval/summary.png" in (bench / "summary.html").read_text()
    capsys.readouterr()
    stamp = (bench / "runs" / NAMES[0] / "bench_record.json").stat().st_mtime_ns
    assert polgs("bench", out, "-o", bench, "--no-pol", *TINY_FIT) == 0
    assert "0 to fit, 2 already done" in capsys.readouterr().err
    assert (bench / "runs" / NAMES[0] / "bench_record.json").stat().st_mtime_ns == stamp
    assert polgs("bench", out, "-o", bench, *TINY_FIT) == 1  # without --no-pol: other options
    err = capsys.readouterr().err
    assert "other fit options (use_pol)" in err and err.count("\n") == 1
    assert polgs("bench", out, "-o", bench, "--workers", 0) == 2  # a usage error
    assert capsys.readouterr().err == "polgs bench: error: --workers must be at least 1\n"
    assert polgs("bench", tmp_path / "nowhere") == 1
    assert "no folder at" in capsys.readouterr().err


@pytest.mark.ray
def test_bench_through_ray_object_store(local_suite, ray_cluster, tmp_path):
    import csv

    _, out = local_suite
    one = out / NAMES[1]  # a single dataset folder is a bench root too
    assert polgs("bench", one, "-o", tmp_path / "b", "--executor", "ray", *TINY_FIT) == 0
    rows = list(csv.DictReader((tmp_path / "b" / "results.csv").open()))
    assert [(r["name"], r["status"]) for r in rows] == [(NAMES[1], "done")]
    run = tmp_path / "b" / "runs" / NAMES[1]
    assert (run / "metrics.json").is_file() and (run / "renders").is_dir() and not (run / "checkpoint.npz").exists()


def test_shipped_12_object_suite_dry_run(tmp_path, capsys):
    """The worked example of docs/suites.md expands as documented (nothing rendered)."""
    from polsynth.cli import main

    assert main(["suite", str(ROOT / "scenes" / "suites" / "objects12.toml"), "-o", str(tmp_path), "--dry-run"]) == 0
    cap = capsys.readouterr()
    assert "objects12: 12 entries, 432 views; 36 units (432 views) to render" in cap.err
    assert "blob-s0__plastic__sky  seed" in cap.out  # the dry run lists the entries on stdout
    m = json.loads((tmp_path / MANIFEST).read_text())
    names = [e["name"] for e in m["entries"]]
    assert names[0] == "blob-s0__plastic__sky" and names[-1] == "vase-s2__plastic__sky" and len(set(names)) == 12
    assert not any((tmp_path / n).exists() for n in names)
    assert len(list((tmp_path / "_scenes" / "meshes").glob("*.ply"))) == 12
