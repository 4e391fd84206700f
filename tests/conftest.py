import os
import shutil
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))
ROOT = Path(__file__).resolve().parents[1]

# README's test command runs the suite on pytest-xdist workers, whole files per worker
# (-n auto --dist loadfile --no-loadscope-reorder). These files take the longest (module fixtures that
# fit or render for minutes); handed out first, the short files fill the other workers beside them
# instead of one of these running alone at the end. Longest first; the rest keep their collection order.
LONGEST_FIRST = (  # by a serial run's --durations (the round trips fit several runs at once: they count double)
    "test_roundtrip.py",
    "test_roundtrip_mono.py",
    "test_suite.py",
    "test_fit.py",
    "test_run_guards.py",
    "test_coarse.py",
    "test_interop_pandora.py",
    "test_bench_profile.py",
    "test_readme_example.py",
    "test_hostile_data.py",
    "test_densify_budget.py",
    "test_occlusion.py",
    "test_cli_runner.py",
    "test_cli_io.py",
)


SLOW_TIMEOUT_S = 4 * 3600
"""pytest-timeout's limit for a test marked slow (full-size round trips fit for an hour and more); the others
have pyproject's `timeout`."""


def pytest_collection_modifyitems(config, items):
    """Tests marked slow get SLOW_TIMEOUT_S (unless they name their own); on an xdist worker, LONGEST_FIRST's
    files go first (a serial run keeps the collection order)."""
    for item in items:
        if item.get_closest_marker("slow") and not item.get_closest_marker("timeout"):
            item.add_marker(pytest.mark.timeout(SLOW_TIMEOUT_S))
    if not os.environ.get("PYTEST_XDIST_WORKER"):
        return
    rank = {name: k for k, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: tests keep their order in a file


@pytest.fixture
def render_calls(monkeypatch):
    """The keyword arguments of every polgs.raster.render call made during the test, in order (the trainer
    and polgs.contribution import it at call time, so this sees theirs); the renders still run."""
    import polgs.raster as R

    calls, real = [], R.render

    def spy(*a, **k):
        calls.append(k)
        return real(*a, **k)

    monkeypatch.setattr(R, "render", spy)
    return calls


@pytest.fixture(scope="session")
def knot_dataset(tmp_path_factory):
    """The built-in knot scene (procedural mesh and sky, generated into a temp copy), 3 orbit views
    of 48x40 at 16 spp with --split: a small but complete dataset shared by several tests."""
    from polgs.dataset import load_dataset
    from polsynth_helpers import run_cli

    tmp = tmp_path_factory.mktemp("knot")
    shutil.copy(ROOT / "scenes" / "knot.xml", tmp / "knot.xml")
    assert run_cli("render", tmp / "knot.xml", "-o", tmp / "ds", "--views", 3, "--width", 48, "--height", 40,
                   "--spp", 16, "--split", "--elevation=-20:70") == 0
    return load_dataset(tmp / "ds")


@pytest.fixture(scope="session")
def sphere_dir(tmp_path_factory):
    """The analytic sphere dataset (4 views, 32²) shared by the trainer tests: its folder."""
    from analytic_scene import make_sphere_dataset

    root = tmp_path_factory.mktemp("sphere")
    make_sphere_dataset(root / "ds", n_views=4, size=32)
    return root / "ds"


@pytest.fixture(scope="session")
def sphere(sphere_dir):
    """The analytic sphere dataset, loaded (tests/test_fit.py overrides this name with the folder)."""
    from polgs.dataset import load_dataset

    return load_dataset(sphere_dir)


@pytest.fixture(autouse=True)
def restore_threads():
    """Dr.Jit's thread count taken before every test, restored after: a Trainer with threads=1 sets one
    thread, and a process left at one thread hangs Mitsuba's EXR reader and scene loader in a later test of
    the same worker (autouse, so that no test can forget it; the tests that name it get this same fixture).
    A module or session fixture's Trainer runs before this fixture takes the count: polgs.api.fit puts the
    caller's count back itself (tests/test_api.py), a bare Trainer in such a fixture must too."""
    import drjit as dr

    old = dr.thread_count()
    yield
    dr.set_thread_count(old)
