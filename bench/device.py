"""Issue 21's GPU figures in one call of the device tool (docs/bench.md "On a GPU: the prepared device run").

    python bench/device.py wheels                  # here: what the device lacks, as cp312 wheels, into .whl/
    python3 bench/device.py run                    # there, in one call: carry [".whl"], timeout_s 600
    python bench/device.py run --smoke --out DIR   # a CPU check of the script itself: tiny sizes, minutes

The device machine (docs/bench.md) has Python 3.12, numpy, scipy, Pillow, tqdm, torch and pytest, but no
registry and none of Dr.Jit, Mitsuba, OpenEXR, trimesh or tyro; `wheels` downloads those (the versions this
project is tested with) and drops the Mitsuba variants the run never loads, so that the working tree and
the wheels stay under the tool's 64 MiB. `run` unzips them into a scratch folder (none of the wheels has a
.data part, so unzipping is installing), then runs its stages in order of worth, each under its own limit
inside one deadline (--deadline-s): the environment, the CUDA tests, bench/raster.py, the blob rendered at
256² (the bench setting: 36 views, 256 spp), bench/step.py at 100k surfels, a default fit at 256² and its
eval, then the same at 512² (64 spp: the GT noise does not change a fit's time). Fits write no mesh
(`--mesh none`: open3d is too large to carry), so eval reports no Chamfer. A stage that fails or runs out
of time is recorded and the next one runs; a fit cut short reports the iteration it reached and its rate.
Everything goes to OUT/device.log; OUT/device.md is the table (stage, status, seconds, figures) and
OUT/fit256.json / fit512.json the fits' summaries and metrics. OUT is --out, else $OUT (the device tool's).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import select
import shutil
import signal
import subprocess
import sys
import time
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from polgs.summary import read_log  # noqa: E402  (stdlib only: importable before the wheels are unzipped)

# cp312 wheels the device lacks, at the versions this machine runs (pip list here); tyro's two dependencies
# that are not on the device ride along.
WHEELS = ("drjit==1.5.0", "mitsuba==3.9.1", "openexr==3.5.5", "trimesh==5.2.5", "tyro==1.0.17",
          "docstring-parser==0.18.0", "typeguard==4.7.0")
PLATFORMS = ("manylinux_2_28_x86_64", "manylinux_2_27_x86_64", "manylinux_2_17_x86_64", "manylinux2014_x86_64")
# the Mitsuba variants a run may render with: CUDA first (OptiX, from the driver), then LLVM (if the device has
# a libLLVM >= 16); polsynth needs a JIT variant (its rays are arrays), so no scalar one
VARIANTS = ("cuda_ad_spectral_polarized", "llvm_ad_spectral_polarized")
CARRY_LIMIT = 64 * 2**20  # the device tool's limit on the working tree plus carried paths
CUDA_TEST_FILES = ("tests/test_raster.py", "tests/test_median_depth.py", "tests/test_envmap.py",
                   "tests/test_fresnel.py", "tests/test_losses.py", "tests/test_pbrdf.py")


def trim_mitsuba(src: Path, dst: Path, keep=VARIANTS) -> list[str]:
    """Copy the Mitsuba wheel `src` to `dst` without the variant modules outside `keep` (each variant is one
    `mitsuba/<variant>.cpython-*.so`; the library, plugins and data every variant needs stay). Returns the
    names dropped."""
    variant_module = re.compile(r"^mitsuba/((?:scalar|llvm|cuda)_[a-z_]+)\.cpython-[^/]+\.so$")
    dropped = []
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w", zipfile.ZIP_DEFLATED) as zout:
        for info in zin.infolist():
            m = variant_module.match(info.filename)
            if m and m.group(1) not in keep:
                dropped.append(info.filename)
                continue
            zout.writestr(info, zin.read(info), compress_type=zipfile.ZIP_DEFLATED)
    return dropped


def tree_bytes(root: Path) -> int:
    """Bytes the device tool sends of this checkout: git's tracked and untracked-not-ignored files."""
    names = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=root,
                           capture_output=True, check=True).stdout.split(b"\0")
    return sum((root / n.decode()).stat().st_size for n in names if n and (root / n.decode()).is_file())


def cmd_wheels(args) -> int:
    dest = Path(args.dest)
    dest.mkdir(parents=True, exist_ok=True)
    raw = dest / "download"
    raw.mkdir(exist_ok=True)
    pip = [sys.executable, "-m", "pip", "download", "-q", "--no-deps", "--only-binary=:all:", "--python-version",
           "3.12", "--implementation", "cp", *[a for p in PLATFORMS for a in ("--platform", p)], "--platform",
           "any", "-d", str(raw)]
    r = subprocess.run(pip + list(WHEELS))
    if r.returncode:
        print(f"device.py: error: pip download of {', '.join(WHEELS)} failed (rc {r.returncode})", file=sys.stderr)
        return 1
    for w in raw.glob("*.whl"):
        if w.name.startswith("mitsuba-"):
            dropped = trim_mitsuba(w, dest / w.name)
            print(f"device.py: {w.name}: {len(dropped)} variant modules left out, kept {', '.join(VARIANTS)}")
        else:
            shutil.copy2(w, dest / w.name)
    shutil.rmtree(raw)
    wheels = sorted(dest.glob("*.whl"))
    total = sum(w.stat().st_size for w in wheels) + tree_bytes(ROOT)
    for w in wheels:
        print(f"  {w.stat().st_size / 2**20:6.1f} MiB  {w.name}")
    print(f"device.py: {len(wheels)} wheels in {dest}; with the working tree {total / 2**20:.1f} MiB "
          f"(the device tool takes {CARRY_LIMIT // 2**20} MiB)")
    if total > CARRY_LIMIT:
        print("device.py: error: over the device tool's limit", file=sys.stderr)
        return 1
    return 0


def install(wheel_dir: Path, site: Path) -> list[str]:
    """Unzip into `site` the wheels of `wheel_dir` that this Python can load (cp3XY of its version, or pure)
    and lacks (the package not installed at that version); none has a .data part, so unzipping is
    installing. Returns what happened to each wheel, one line each."""
    from importlib.metadata import PackageNotFoundError, version

    tag = f"cp{sys.version_info.major}{sys.version_info.minor}"
    site.mkdir(parents=True, exist_ok=True)
    done = []
    for w in sorted(wheel_dir.glob("*.whl")):
        dist, ver, py = w.name.split("-")[:3]
        if py not in (tag, "py3", "py2.py3"):
            done.append(f"{w.name}: not for this Python ({tag}), left out")
            continue
        try:
            have = version(dist)
        except PackageNotFoundError:
            have = None
        if have == ver:
            done.append(f"{dist} {ver}: already installed")
            continue
        with zipfile.ZipFile(w) as z:
            z.extractall(site)
        done.append(f"{dist} {ver}: unzipped")
    return done


@dataclass
class Stage:
    name: str
    limit_s: float
    argv: list[str]
    status: str = "not run"
    seconds: float = 0.0
    figures: str = ""
    output: str = field(default="", repr=False)


class Runner:
    """Runs stages one after another inside a deadline; each stage's output goes to the log as it comes."""

    def __init__(self, log: Path, deadline_s: float, env: dict, clock=time.monotonic):
        self.log, self.env, self.clock = log, env, clock
        self.end = clock() + deadline_s
        self.stages: list[Stage] = []

    def left(self) -> float:
        return self.end - self.clock()

    def run(self, st: Stage, min_s: float = 10.0) -> Stage:
        self.stages.append(st)
        limit = min(st.limit_s, self.left())
        if limit < min_s:
            st.status = f"skipped ({self.left():.0f} s left of the deadline)"
            self.write(f"\n=== {st.name}: {st.status}\n")
            return st
        shown = ["<script>" if "\n" in a else a for a in st.argv]
        self.write(f"\n=== {st.name} (limit {limit:.0f} s): {' '.join(shown)}\n")
        t0 = self.clock()
        chunks = []
        try:
            p = subprocess.Popen(st.argv, cwd=ROOT, env=self.env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                 start_new_session=True)
        except OSError as e:
            st.status, st.output = f"could not start ({e})", ""
            self.write(st.status + "\n")
            return st
        timed_out = False
        try:
            fd = p.stdout.fileno()
            while True:  # raw reads: progress bars end their lines with \r, so no readline
                if self.clock() > t0 + limit:
                    timed_out = True
                    break
                ready, _, _ = select.select([fd], [], [], 1.0)
                if ready:
                    data = os.read(fd, 1 << 16)
                    if not data:
                        break
                    text = data.decode(errors="replace")
                    chunks.append(text)
                    self.write(text)
        finally:
            if p.poll() is None:  # an interrupt first: a fit saves its checkpoint and exits 130
                os.killpg(p.pid, signal.SIGINT)
                try:
                    p.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    os.killpg(p.pid, signal.SIGKILL)
                    p.wait()
        st.status = (f"timed out after {limit:.0f} s" if timed_out else
                     "ok" if p.returncode == 0 else f"failed (rc {p.returncode})")
        st.seconds = self.clock() - t0
        st.output = "".join(chunks)
        self.write(f"=== {st.name}: {st.status} in {st.seconds:.1f} s\n")
        return st

    def write(self, text: str) -> None:
        with open(self.log, "a") as f:
            f.write(text)
        sys.stdout.write(text)
        sys.stdout.flush()


def pytest_counts(output: str) -> str:
    """pytest's closing line ("3 passed, 2 skipped in 4.1s"), or ''."""
    lines = [ln.strip(" =") for ln in output.splitlines() if re.search(r"\d+ (passed|failed|error|skipped)", ln)]
    return lines[-1] if lines else ""


def fit_figures(run_dir: Path) -> dict:
    """What a fit left: fit_summary.json (train seconds, surfels) and metrics.json when it finished, else the
    last log line's iteration and rate."""
    out = {}
    s = run_dir / "fit_summary.json"
    if s.is_file():
        out["summary"] = json.loads(s.read_text())
    m = run_dir / "metrics.json"
    if m.is_file():
        met = json.loads(m.read_text())
        out["metrics"] = {k: met[k] for k in ("normal_mae_deg", "aop_err_deg", "aop_flip_frac", "psnr_s0",
                                              "chamfer_rel") if k in met}
    log = run_dir / "log.jsonl"
    if log.is_file():  # a fit killed at the deadline may leave a partial last line: read_log skips it
        rows = [r for r in read_log(log)[0] if "it_per_s" in r]
        if rows:  # a line's it_per_s is the mean rate since the fit (re)started, not since the line before
            last = rows[-1]
            out["last_log"] = {k: last[k] for k in ("iteration", "surfels", "it_per_s")}
            out["last_log"]["seconds_logged"] = last["iteration"] / max(last["it_per_s"], 1e-9)
    return out


def fit_line(fig: dict) -> str:
    parts = []
    s = fig.get("summary")
    if s:
        parts.append(f"train {s['train_seconds']:.1f} s, {s['iterations']} it, {s['surfels']} surfels")
    elif "last_log" in fig:
        ll = fig["last_log"]
        parts.append(f"cut short at iteration {ll['iteration']} after {ll['seconds_logged']:.0f} s of training "
                     f"({ll['it_per_s']:.1f} it/s on average, {ll['surfels']} surfels)")
    met = fig.get("metrics")
    if met:
        parts.append(", ".join(f"{k} {v:.4g}" for k, v in met.items()))
    return "; ".join(parts)


def tail_lines(output: str, pattern: str, n: int = 12) -> str:
    return "\n".join([ln for ln in output.splitlines() if re.search(pattern, ln)][-n:])


def report(path: Path, stages: list[Stage], header: str) -> None:
    rows = ["| stage | status | seconds | figures |", "|---|---|---|---|"]
    for st in stages:
        fig = st.figures.replace("|", "\\|").replace("\n", " / ")  # a pipe in a figure would end its cell
        rows.append(f"| {st.name} | {st.status} | {st.seconds:.1f} | {fig} |")
    blocks = [f"### {st.name}\n```\n{st.figures}\n```" for st in stages if "\n" in st.figures]
    path.write_text(header + "\n\n" + "\n".join(rows) + "\n\n" + "\n\n".join(blocks) + "\n")


def cmd_run(args) -> int:
    out = Path(args.out or os.environ.get("OUT") or "/tmp/polgs-device")
    out.mkdir(parents=True, exist_ok=True)
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    installed, paths = [], [str(ROOT)]
    wheel_dir = ROOT / ".whl"
    if wheel_dir.is_dir() and any(wheel_dir.glob("*.whl")):
        installed = install(wheel_dir, work / "site")
        paths.insert(0, str(work / "site"))
    env["PYTHONPATH"] = os.pathsep.join(paths + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
    # CUDA unless told otherwise: polgs.backend's "auto" looks for libcuda where ldconfig lists it, and a device
    # container may keep the driver elsewhere (Dr.Jit finds it on its loader path all the same)
    backend = args.backend or (None if args.smoke else "cuda")
    if backend:
        env["POLGS_BACKEND"] = backend
    log = out / "device.log"
    log.write_text("")
    R = Runner(log, args.deadline_s, env)
    if installed:
        R.write("wheels:\n" + "\n".join("  " + x for x in installed) + "\n")
    py = sys.executable
    smoke = args.smoke
    # (image size, views, spp, iterations: None = the default schedule)
    sizes = [(32, 4, 4, 20)] if smoke else [(256, 36, 256, None), (512, 36, 64, None)]

    only = set(args.only.split(",")) if args.only else {"tests", "raster", "step", *(str(z[0]) for z in sizes)}
    unrendered = []
    st = R.run(Stage("environment", 60, [py, "-c", ENV_PROBE]))
    st.figures = tail_lines(st.output, r"^(gpu|drjit|backend|python|cpu|libs)", 8)
    if installed:
        counts = {k: sum(1 for x in installed if x.endswith(k)) for k in ("unzipped", "already installed", "left out")}
        st.figures += "\nwheels: " + ", ".join(f"{n} {k}" for k, n in counts.items())

    if "tests" in only:
        tests = R.run(Stage("CUDA tests", 30 if smoke else 180,
                            [py, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-o", "addopts=", "-m", "not slow",
                             "-k", "cuda", *(CUDA_TEST_FILES[:1] if smoke else CUDA_TEST_FILES)]))
        tests.figures = pytest_counts(tests.output)
    if "raster" in only:
        raster = R.run(Stage("bench/raster.py", 60 if smoke else 150,
                             [py, "bench/raster.py", "--threads", "0", "--torch-max-n", "100000",
                              *(["--quick", "--steps", "2", "--torch-steps", "0"] if smoke else
                                ["--torch-steps", "1"])]))
        raster.figures = tail_lines(raster.output, r"^\s*\d+\s+\d+\s|^machine|^\s+N\s", 10)

    variant = args.variant
    for k, (res, views, spp, iters) in enumerate(sizes):
        want_step, want_fit = k == 0 and "step" in only, str(res) in only
        if not (want_step or want_fit):
            continue
        data, run = work / f"blob{res}", work / f"run{res}"
        render = None
        for v in ([variant] if variant else VARIANTS):
            render = R.run(Stage(f"render {res}² ({v})", 60 if smoke else 150,
                                 [py, "-m", "polsynth.cli", "render", "scenes/blob.xml", "-o", str(data), "--views",
                                  str(views), "--width", str(res), "--height", str(res), "--spp", str(spp),
                                  "--variant", v]))
            if render.status == "ok":
                variant = v
                break
            shutil.rmtree(data, ignore_errors=True)
        if render is None or render.status != "ok":
            unrendered.append(f"{res}²")
            continue
        if want_step:
            step = R.run(Stage("bench/step.py", 60 if smoke else 120,
                               [py, "bench/step.py", str(data), "--surfels", "2000" if smoke else "100000",
                                "--steps", "2" if smoke else "20", "--warmup-steps", "8" if smoke else "72",
                                "--threads", "0", "--out", str(work / "step-run")]))
            step.figures = tail_lines(step.output, r"^real Trainer\.step|^rasterizer alone|^N=", 4)
        if not want_fit:
            continue
        shutil.rmtree(run, ignore_errors=True)  # no figures of an earlier call's fit left to be read as this one's
        fit = R.run(Stage(f"fit {res}²", 120 if smoke else 420,
                          [py, "-m", "polgs.cli", "fit", str(data), "-o", str(run), "--force", "--mesh", "none",
                           *(["--backend", backend] if backend else []),
                           *(["--iterations", str(iters)] if iters else [])]), min_s=30)
        if fit.status == "ok":
            ev = R.run(Stage(f"eval {res}²", 60, [py, "-m", "polgs.cli", "eval", str(run), "--gt", str(data)]))
            ev.figures = "see the fit's row"
        fig = fit_figures(run)
        fit.figures = fit_line(fig)
        (out / f"fit{res}.json").write_text(json.dumps(fig, indent=1))

    header = (f"# bench/device.py run ({'smoke, ' if smoke else ''}{time.strftime('%Y-%m-%d %H:%M:%S')}; "
              f"deadline {args.deadline_s:.0f} s, {R.left():.0f} s left)")
    report(out / "device.md", R.stages, header)
    sys.stdout.write((out / "device.md").read_text())
    bad = [s.name for s in R.stages if s.status != "ok" and not s.name.startswith("render")]
    if bad or unrendered:
        print(f"device.py: not ok: {', '.join(bad + [f'no render at {r}' for r in unrendered])}", file=sys.stderr)
    return 1 if bad or unrendered else 0


ENV_PROBE = r"""
import os, platform, subprocess, sys
print("python", sys.version.split()[0], platform.machine())
try:
    g = subprocess.run(["nvidia-smi", "--query-gpu=name,driver_version,memory.total", "--format=csv,noheader"],
                       capture_output=True, text=True, timeout=20).stdout.strip()
except (OSError, subprocess.TimeoutExpired):
    g = "none (no nvidia-smi)"
print("gpu", g or "none")
print("cpu", os.cpu_count(), "cores")
import ctypes.util, glob
try:
    cache = subprocess.run(["ldconfig", "-p"], capture_output=True, text=True, timeout=20).stdout
except (OSError, subprocess.TimeoutExpired):
    cache = ""
optix = sorted({ln.split("=>")[-1].strip() for ln in cache.splitlines() if "libnvoptix" in ln})
print("libs: libnvoptix", ", ".join(optix + glob.glob("/usr/local/nvidia/lib*/libnvoptix*")) or "none",
      "| libcuda", ctypes.util.find_library("cuda"), end=" | ")
from polgs.backend import find_libllvm
print("libLLVM >= 16", find_libllvm())
import drjit as dr
print("drjit", dr.__version__, "cuda", dr.has_backend(dr.JitBackend.CUDA), "llvm", dr.has_backend(dr.JitBackend.LLVM))
from polgs import backend as B
try:
    print("backend", B.backend())
except Exception as e:  # polgs.errors.BackendError: no such backend here
    print("backend none:", e)
    raise SystemExit(1)
"""


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    w = sub.add_parser("wheels", help="download the device's missing packages as cp312 wheels")
    w.add_argument("--dest", default=str(ROOT / ".whl"), help="folder for the wheels (default: .whl/, ignored)")
    r = sub.add_parser("run", help="the stages, on the device machine")
    r.add_argument("--out", default=None, help="folder for device.log / device.md (default: $OUT)")
    r.add_argument("--work", default="/tmp/polgs-device-work", help="scratch folder: datasets, runs, packages")
    r.add_argument("--deadline-s", type=float, default=540.0, help="all stages together (default 540 s)")
    r.add_argument("--backend", choices=("llvm", "cuda"), default=None,
                   help="POLGS_BACKEND for every stage (default: cuda; with --smoke, auto)")
    r.add_argument("--variant", choices=VARIANTS, default=None,
                   help="Mitsuba variant for the renders (default: the first of these that renders)")
    r.add_argument("--only", default=None,
                   help="comma-separated stages (default all): tests, raster, step, 256 (render, fit and eval at "
                        "256²), 512 (32 with --smoke); the environment always runs")
    r.add_argument("--smoke", action="store_true", help="tiny sizes: a check of the script on any machine")
    args = ap.parse_args(argv)
    if args.cmd == "run" and args.deadline_s <= 0:
        ap.error("--deadline-s must be positive")
    if args.cmd == "run" and args.only:
        unknown = set(args.only.split(",")) - {"tests", "raster", "step", "256", "512", "32"}
        if unknown:
            ap.error(f"--only: unknown stage {', '.join(sorted(unknown))} (tests, raster, step, 256, 512, 32)")
    return cmd_wheels(args) if args.cmd == "wheels" else cmd_run(args)


if __name__ == "__main__":
    sys.exit(main())
