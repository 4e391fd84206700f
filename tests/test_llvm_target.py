"""polgs.llvm_target: the LLVM backend's two ways of compiling gathers give the same values, the switch
reaches the compiled kernels, the auto rule and the environment variable behave as documented."""

from __future__ import annotations

import numpy as np
import pytest

import drjit as dr

from polgs import backend as B
from polgs import llvm_target as LT
from polgs.imageops import SSIMTarget, ssim_fused
from raster_scenes import random_scene, to_drjit



def _switchable() -> bool:
    try:
        B.set_backend("llvm")
    except B.BackendError:
        return False
    return LT.available()


needs_switch = pytest.mark.skipif(not _switchable(), reason="this Dr.Jit / CPU has no switchable LLVM gather "
                                  "lowering (not x86, or no libLLVM)")


@pytest.fixture
def restore_mode():
    """Leave the process in the mode it had (other tests compile under it)."""
    B.set_backend("llvm")
    before = LT.current()
    yield
    LT.configure(before)


def _last_ir(fn):
    """The IR of the kernels compiled while running fn (fresh values, so nothing comes from a cache hit)."""
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    dr.kernel_history()
    try:
        fn()
        dr.sync_thread()
        h = dr.kernel_history()
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)
    irs = [k["ir"] for k in h if k["type"] == dr.KernelType.JIT]
    assert irs, "no kernel was compiled"
    return [ir if isinstance(ir, str) else ir.getvalue() for ir in irs]


def _gather_kernel(salt: int):
    from drjit.llvm import UInt32

    src = UInt32(np.arange(64, dtype=np.uint32))
    idx = UInt32(np.arange(64, dtype=np.uint32)[::-1].copy())
    dr.eval(src, idx)
    return lambda: dr.eval(dr.gather(UInt32, src, idx) + salt)


def test_choose_rule():
    assert LT.choose(1.0, 0.25) == "scalar"
    assert LT.choose(1.0, LT.AUTO_RATIO) == "scalar"
    assert LT.choose(1.0, LT.AUTO_RATIO + 0.01) == "vector"
    assert LT.choose(1.0, 2.0) == "vector"


def test_bad_environment_value_is_one_clear_error(monkeypatch, restore_mode):
    monkeypatch.setenv(LT.ENV, "fast")
    with pytest.raises(ValueError, match="POLGS_LLVM_GATHERS='fast' is not one of auto, vector, scalar"):
        LT.configure()
    with pytest.raises(B.BackendError, match="POLGS_LLVM_GATHERS"):  # set_backend checks it up front
        B.set_backend("llvm")


@needs_switch
def test_auto_follows_the_probe(monkeypatch, restore_mode):
    for times, want in (((1.0, 0.2), "scalar"), ((1.0, 0.9), "vector")):
        monkeypatch.setattr(LT, "_probe_times", None)
        monkeypatch.setattr(LT, "probe", lambda t=times: t)
        assert LT.configure("auto") == want
        assert LT.current() == want


@needs_switch
def test_backend_set_up_runs_no_probe_the_first_scope_configures(monkeypatch, restore_mode):
    """set_backend only checks the variable; the first gathers() scope configures from it (and probes)."""

    def no_probe(*a, **k):
        raise AssertionError("probed at set-up")

    monkeypatch.setattr(LT, "_mode", None)
    monkeypatch.setattr(LT, "_probe_times", None)
    monkeypatch.setattr(LT, "probe", no_probe)
    B.set_backend("llvm")
    assert LT._mode is None and LT.probe_times() is None
    monkeypatch.setenv(LT.ENV, "scalar")
    with LT.gathers():
        assert LT.current() == "scalar" and all(_scalar(12))


@needs_switch
def test_probe_times_both_ways():
    tv, ts = LT.probe(n=4096, reps=1)
    assert np.isfinite([tv, ts]).all() and tv > 0 and ts > 0


def _scalar(salt):
    return [LT.SCALAR_FEATURE in ir for ir in _last_ir(_gather_kernel(salt))]


@needs_switch
def test_mode_reaches_the_compiled_kernels_inside_its_scope_only(restore_mode):
    LT.configure("scalar")
    assert not any(_scalar(1))  # outside gathers(): Dr.Jit's default for everything else in the process
    with LT.gathers():
        assert all(_scalar(2))
        with LT.vector_gathers():
            assert not any(_scalar(3))
        assert all(_scalar(4))  # restored after the inner scope
    assert not any(_scalar(5))
    LT.configure("vector")
    with LT.gathers():
        assert not any(_scalar(6))


@needs_switch
def test_trainer_step_compiles_in_the_configured_mode(restore_mode, monkeypatch):
    """Trainer.step runs its kernels inside gathers(): a kernel it evaluates carries the mode's feature."""
    from polgs import fit

    seen = []

    def spy(self, it):
        seen.extend(_scalar(7 + it))
        return None

    monkeypatch.setattr(fit.Trainer, "_step", spy)
    for mode, want in (("scalar", True), ("vector", False)):
        seen.clear()
        LT.configure(mode)
        fit.Trainer.step(object.__new__(fit.Trainer), {"scalar": 0, "vector": 1}[mode])
        assert seen and all(v == want for v in seen), mode


def _render_and_grads():
    from polgs.raster import render

    scene = random_scene(3, n=60, width=40, height=32, c=4)
    xs = to_drjit(*scene[1:], grad=True)
    out = render(scene[0], *xs)
    m = B.ad()
    rng = np.random.default_rng(7)
    loss = 0
    for o in (out.features, out.alpha, out.depth, out.normal):
        loss = loss + dr.sum(m.TensorXf(rng.normal(size=o.shape).astype(np.float32)) * o, axis=None)
    # the fused SSIM (a gather per tap) against a fixed target, on the feature image
    img = out.features[:, :, :3]
    tgt = SSIMTarget(m.TensorXf(rng.uniform(size=img.shape).astype(np.float32)))
    loss = loss + ssim_fused(img, tgt)
    dr.backward(loss)
    vals = [o.numpy() for o in (out.features, out.alpha, out.depth, out.normal)]
    return vals, [np.asarray(dr.grad(x).numpy()) for x in xs]


@needs_switch
def test_scalar_and_vector_gathers_agree(restore_mode):
    """Rasterizer (binning, forward, backward) and the fused SSIM: the same images and gradients, bit for bit
    (the loads change, not the arithmetic), on one thread (conftest restores the count): on the pool the
    backward's float atomics add in the threads' order (what `--threads 1` exists for), so two passes can
    differ in the last bits."""
    dr.set_thread_count(1)
    LT.configure("vector")
    with LT.gathers():
        v_out, v_grad = _render_and_grads()
    LT.configure("scalar")
    with LT.gathers():
        s_out, s_grad = _render_and_grads()
    assert any(np.abs(g).max() > 0 for g in v_grad)
    for a, b in zip(v_out + v_grad, s_out + s_grad):
        np.testing.assert_array_equal(b, a)


def test_without_the_target_functions_everything_stays_vector(monkeypatch, restore_mode):
    """A Dr.Jit without the symbols (or a non-x86 CPU): configure() keeps Dr.Jit's default, whatever the
    request, and gathers() changes nothing."""

    def no_library(*a, **k):
        raise OSError("no libdrjit-core here")

    monkeypatch.setattr(LT.ctypes, "CDLL", no_library)
    for name in ("_core", "_base", "_mode", "_probe_times"):
        monkeypatch.setattr(LT, name, None)
    assert not LT.available()
    assert LT.configure("scalar") == "vector" and LT.current() == "vector"
    assert LT.probe_times() is None  # no probe ran
    assert LT.vector_width() is None and LT.target_cpu() is None  # the tile layout then takes the wide one
    with LT.gathers():
        assert not any(_scalar(11))


def test_the_packet_width_is_read_on_any_cpu(monkeypatch, restore_mode):
    """vector_width() and target_cpu() come from Dr.Jit's own target, also where the gather switch is not
    available (a CPU without AVX, e.g. ARM NEON's 4-lane packets); this machine's width is one Dr.Jit uses."""
    width = LT.vector_width()
    assert width is None or width in (4, 8, 16)
    assert (width is None) == (LT.target_cpu() is None)
    LT.available()
    if LT._core is None or not LT._core.ok:
        pytest.skip("this Dr.Jit has no target functions")
    monkeypatch.setattr(LT, "_base", (b"apple-m1", b"+neon,+fp-armv8", 4))
    assert not LT.available() and LT.vector_width() == 4 and LT.target_cpu() == "apple-m1"
