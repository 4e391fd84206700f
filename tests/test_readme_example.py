"""README.md's "Use it from Python" example, run as written (its sizes are set in the example itself): the
code block is taken from the README, run in a fresh interpreter in a folder holding a copy of the scene it
names, and must print the headline metrics of a fit that learned the blob's shape."""

import math
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def readme_example() -> str:
    text = (ROOT / "README.md").read_text()
    section = text.split("\n## Use it from Python\n", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```python\n(.*?)```", section, re.S)
    assert len(blocks) == 1, "the section holds one python block"
    return blocks[0]


def test_readme_example_runs(tmp_path):
    code = readme_example()
    assert len(code.strip().splitlines()) <= 12  # a ~10-line example
    (tmp_path / "scenes").mkdir()
    shutil.copy(ROOT / "scenes" / "blob.xml", tmp_path / "scenes")
    shutil.copytree(ROOT / "scenes" / "envmaps", tmp_path / "scenes" / "envmaps")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    r = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    m = dict(re.findall(r"(\w+)=([-\d.e+naif]+)", r.stdout))
    assert {"normal_mae_deg", "chamfer", "psnr_s0", "aop_err_deg"} <= set(m), r.stdout
    assert math.isfinite(float(m["normal_mae_deg"])) and float(m["normal_mae_deg"]) < 30, r.stdout
    run = tmp_path / "out" / "py-blob-run"
    assert (run / "metrics.json").is_file() and (run / "mesh.ply").is_file() and (run / "eval" / "summary.html").is_file()
    assert (tmp_path / "out" / "py-blob-data" / "dataset.json").is_file()
