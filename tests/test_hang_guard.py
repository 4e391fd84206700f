"""A hung test fails instead of holding the suite: pyproject's pytest-timeout settings apply (the thread
method, which also ends a test stuck in C code), and tests/conftest.py gives tests marked slow their longer
limit. Each case runs a child pytest on a file written here, with the repository's configuration."""

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _pytest(tmp_path, body, *args):
    (tmp_path / "test_child.py").write_text(body)
    env = {**os.environ, "PYTHONPATH": str(ROOT / "tests")}
    env.pop("PYTEST_XDIST_WORKER", None)
    return subprocess.run([sys.executable, "-m", "pytest", "-q", "-c", str(ROOT / "pyproject.toml"),
                           "--rootdir", str(tmp_path), "-p", "no:cacheprovider", *args, str(tmp_path / "test_child.py")],
                          capture_output=True, text=True, cwd=tmp_path, env=env, timeout=300)


def test_a_test_that_waits_forever_fails_with_every_threads_stack(tmp_path):
    body = "import threading\n\ndef test_waits():\n    threading.Event().wait()\n"
    r = _pytest(tmp_path, body, "-o", "timeout=2")
    out = r.stdout + r.stderr
    assert r.returncode != 0 and "Timeout" in out and "test_waits" in out, out


def test_the_configured_limits(tmp_path):
    import conftest

    body = ("import pytest\n\n"
            "def test_default(request):\n"
            "    assert request.config.getini('timeout') == '900'\n"
            "    assert request.config.getini('timeout_method') == 'thread'\n\n"
            "@pytest.mark.slow\n"
            "def test_slow(request):\n"
            f"    assert request.node.get_closest_marker('timeout').args == ({conftest.SLOW_TIMEOUT_S},)\n")
    r = _pytest(tmp_path, body, "-p", "conftest", "-m", "slow or not slow")
    assert r.returncode == 0 and "2 passed" in r.stdout, r.stdout + r.stderr
