"""Checkpoints as the merge of the components' states: a resumed fit equals the uninterrupted one in every
component (surfels, environment, optimizer moments, density control and its rng, view sampler), across a
densification step and an opacity reset; a resume carves the hull only for the silhouette band's prior; a stop signal writes
one checkpoint; checkpoints of the previous layout still load; one that does not fit is one clear error."""

import json
import signal

import numpy as np
import pytest

from polgs import fit as fit_mod
from polgs.atomic import save_npz_atomic
from fit_settings import settings
from polgs.checkpoint import CheckpointError
from polgs.densify import DensifyConfig
from polgs.fit import Trainer, TrainingInterrupted

COMPONENTS = ("model", "env", "opt", "dens", "views")  # and, past the warm-up, "occlusion" (its grid)


def cfg(**kw):
    # 4 views: densification every 4 iterations (at 4 and 8), an opacity reset at 6
    base = dict(iterations=10, n_init=500, hull_grid=32, warmup=2, env_resolution=8, log_every=1,
                checkpoint_every=1000, mesh_resolution=64, threads=1,
                densify=DensifyConfig(start=2, interval=4, stop=10, grad_threshold=1e-6, opacity_reset_every=6,
                                      budget_per_pixel=4.0))
    base.update(kw)
    return settings(**base)


def assert_same_state(a: dict, b: dict, where: str) -> None:
    """Every component's state equal, bit for bit (arrays) or exactly (counts, rng states, view order); the
    occlusion grid (--occlusion, the default) where it was built."""
    assert set(a) == set(b) and set(COMPONENTS) <= set(a) <= {*COMPONENTS, "occlusion"}, where
    for comp in sorted(a):
        assert a[comp].keys() == b[comp].keys(), (where, comp)
        for k, va in a[comp].items():
            vb = b[comp][k]
            if isinstance(va, np.ndarray):
                assert va.shape == vb.shape and np.array_equal(va, vb), f"{where}: {comp}.{k} differs"
            else:
                assert va == vb, f"{where}: {comp}.{k} differs"


def test_resume_equals_the_uninterrupted_run_in_every_component(sphere, tmp_path, restore_threads, monkeypatch):
    # the uninterrupted run, its states taken where the other run is interrupted
    a = Trainer(sphere, tmp_path / "a", *cfg(), progress=False)
    want = {}
    for stop in (5, 7, 10):
        a.run(until=stop)
        want[stop] = a.state_dict()
    # the schedule did what the test is about: a densification before 5, the reset at 6, one at 8
    assert want[5]["model"]["means"].shape[0] != 500 and want[5]["dens"]["resets"] == 0
    assert want[7]["dens"]["resets"] == 1 and want[10]["dens"]["resets"] == 1
    assert want[10]["model"]["means"].shape[0] != want[7]["model"]["means"].shape[0]
    assert np.any(want[5]["dens"]["count"] > 0)  # interrupted with the accumulators half full
    assert want[5]["dens"]["rng"] != want[10]["dens"]["rng"]  # the splits drew from it
    assert "occlusion" in want[5]  # the default --occlusion's grid, built at the warm-up's end: resumed too

    b = Trainer(sphere, tmp_path / "b", *cfg(), progress=False).run(until=5)
    carved, real = [], fit_mod.hull_points
    monkeypatch.setattr(fit_mod, "hull_points", lambda *a, **k: carved.append(1) or real(*a, **k))
    for k, stop in enumerate((7, 10)):  # two resumes from the checkpoint, each in a new trainer
        r = Trainer(sphere, tmp_path / "b", *cfg(resume=True), progress=False)
        assert len(carved) == k  # the checkpoint replaces the hull's seeds: no carving to load it
        assert r.start_it == (5 if stop == 7 else 7)
        assert_same_state(r.state_dict(), want[r.start_it], f"loaded at {r.start_it}")
        r.run(until=stop)
        assert len(carved) == k + 1  # once, when its first step needs the silhouette band's prior
        assert_same_state(r.state_dict(), want[stop], f"resumed to {stop}")
        assert r.iterations_done == stop
    assert b.iterations_done == 5


def test_stop_signal_writes_the_checkpoint_once(sphere, tmp_path, restore_threads):
    for every in (1000, 2):
        tr = Trainer(sphere, tmp_path / f"run{every}", *cfg(checkpoint_every=every, densify=DensifyConfig()),
                     progress=False)
        written = []
        save, step = tr.save_checkpoint, tr.step
        tr.save_checkpoint = lambda it: written.append(it) or save(it)

        def stepping(it):
            out = step(it)
            if it == 3:  # Ctrl-C during the fourth step
                signal.raise_signal(signal.SIGINT)
            return out

        tr.step = stepping
        before = signal.getsignal(signal.SIGINT)  # default_int_handler; SIG_IGN in a shell's background job
        with pytest.raises(TrainingInterrupted, match="interrupted at iteration 4"):
            tr.run()
        assert written == ([4] if every == 1000 else [2, 4]), written
        assert signal.getsignal(signal.SIGINT) is before  # handlers restored
        meta = json.loads(bytes(np.load(tmp_path / f"run{every}" / "checkpoint.npz")["meta"]).decode())
        assert meta["iteration"] == 4


def test_a_checkpoint_of_polgs_0_1_is_refused_in_one_line(sphere, tmp_path, restore_threads):
    """The layout before components owned their state (no version) and a checkpoint without the roughness
    group are no longer read: each is one CheckpointError naming the file (no defaults filled in)."""
    tr = Trainer(sphere, tmp_path / "run", *cfg(), progress=False).run(until=5)
    ck = tr.out / "checkpoint.npz"
    data = dict(np.load(ck))
    meta = json.loads(bytes(data["meta"]).decode())
    old = {**data, "meta": np.frombuffer(json.dumps({k: v for k, v in meta.items() if k != "version"}).encode(),
                                         np.uint8)}
    save_npz_atomic(ck, old)
    with pytest.raises(CheckpointError, match=f"{ck} is a version 1 checkpoint .*older polgs.*version 2 only"):
        Trainer(sphere, tmp_path / "run", *cfg(resume=True), progress=False)
    save_npz_atomic(ck, {k: v for k, v in data.items() if "roughness_logit" not in k})
    with pytest.raises(CheckpointError, match=f"{ck} does not fit this fit .*lacks roughness_logit"):
        Trainer(sphere, tmp_path / "run", *cfg(resume=True), progress=False)


def test_a_checkpoint_that_does_not_fit_is_one_clear_error(sphere, tmp_path, restore_threads):
    Trainer(sphere, tmp_path / "run", *cfg(iterations=2), progress=False).run()
    ck = tmp_path / "run" / "checkpoint.npz"
    with pytest.raises(CheckpointError, match=f"{ck} does not fit this fit.*resolution 8"):
        Trainer(sphere, tmp_path / "run", *cfg(iterations=2, resume=True, env_resolution=4), progress=False)
    data = dict(np.load(ck))
    del data["dens.count"]
    save_npz_atomic(ck, data)
    with pytest.raises(CheckpointError, match=f"{ck} does not fit this fit.*lacks count"):
        Trainer(sphere, tmp_path / "run", *cfg(iterations=2, resume=True), progress=False)


def test_view_sampler_epochs_and_state():
    from polgs.sampler import ViewSampler

    s = ViewSampler(5, seed=3)
    seq = [s.next() for _ in range(7)]
    assert sorted(seq[:5]) == list(range(5))  # every view once per epoch
    t = ViewSampler(5, seed=99)
    t.load_state_dict(s.state_dict())
    assert [t.next() for _ in range(12)] == [s.next() for _ in range(12)]
    with pytest.raises(ValueError, match="outside 0..4"):
        t.load_state_dict({**s.state_dict(), "order": [7]})
