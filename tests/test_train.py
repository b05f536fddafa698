"""Base-field training: reaches a PSNR on a toy scene, exact resume, callbacks, pose hooks; atomic io."""

from __future__ import annotations

import json
from dataclasses import FrozenInstanceError

import pytest
import torch
from torch import nn

from codesign.io import atomic_write_json, atomic_write_text, load_checkpoint, save_checkpoint
from codesign.optim.callbacks import HistoryCallback, LoggingCallback
from codesign.optim.train import (OccupancySettings, RaySettings, TrainOutput, TrainSchedule, train_field,
                                  train_settings)
from codesign.render import RenderSettings, render_image
from tests._toy_scene import VoxelField, sphere_dataset


@pytest.fixture(autouse=True)
def _one_thread():
    # The CI machine is shared: one intra-op thread avoids oversubscription; restored afterwards.
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def data():
    ds = sphere_dataset(n_views=32, res=32)
    held = [8, 24]
    return ds.subset([i for i in range(32) if i not in held]), ds.subset(held)


SMALL = dict(batch_rays=512, n_samples=32, progress=False, lr=0.05, occupancy_warmup=4, occupancy_every=3,
             occupancy_resolution=16)


def test_training_reaches_heldout_psnr_on_the_toy_ball(data):
    train, held = data
    torch.manual_seed(0)
    field = VoxelField(res=16)
    res = train_field(field, train, TrainSchedule(steps=150, lr=0.05), sampling=RaySettings(batch_rays=1024, n_samples=32),
                      occupancy=OccupancySettings(warmup=50), output=TrainOutput(progress=False))
    assert res.steps == 150 and res.stopped_by == "steps"
    kw = {k: v for k, v in res.render_kwargs.items() if k != "ndc"}
    with torch.no_grad():
        for i in range(len(held)):
            out = render_image(field, held.intrinsics[i], held.c2w[i], RenderSettings(**kw))
            mse = float(((out["rgb"] - held.images[i]) ** 2).mean())
            # Measured 26.9 / 27.9 dB on these two held-out views after 150 steps (32.5 dB on training views);
            # 24 dB leaves room for noise but fails if training breaks (an untrained field scores ~9 dB).
            assert -10 * torch.log10(torch.tensor(mse)) > 24.0
            assert float((out["opacity"] - held.masks[i]).abs().mean()) < 0.03


def test_slow_checkpoints_are_spaced_by_their_own_cost(data, tmp_path, monkeypatch):
    """A checkpoint is not written again until ten times its last write's duration has passed: a large field's
    writes cannot take over the run; quick ones still land every ``checkpoint_every`` steps."""
    import time

    import codesign.optim.train as train_module

    writes = []

    def slow_save(path, state):
        writes.append((int(state["step"]), time.perf_counter()))
        time.sleep(0.03)

    class Pace:  # at least 10 ms a step, whatever the machine: 40 steps outlast several spacings
        def on_step(self, snap):
            time.sleep(0.01)

    monkeypatch.setattr(train_module, "save_checkpoint", slow_save)
    train, _ = data
    train_field(VoxelField(res=8), train, **train_settings(steps=40, seed=0, checkpoint_path=tmp_path / "ck.pt",
                                                           checkpoint_every=1, callbacks=(Pace(),), **SMALL))
    during = writes[:-1]  # the last one is the end-of-run checkpoint, always written
    assert writes[-1][0] == 40 and 2 <= len(during) < 20
    assert all(b[1] - a[1] >= 10 * 0.03 for a, b in zip(during, during[1:]))
    writes.clear()
    monkeypatch.setattr(train_module, "save_checkpoint", lambda path, state: writes.append(int(state["step"])))
    train_field(VoxelField(res=8), train, **train_settings(steps=12, seed=0, checkpoint_path=tmp_path / "ck2.pt",
                                                           checkpoint_every=5, **SMALL))
    assert writes == [5, 10, 12]


def test_resume_continues_exactly(data, tmp_path):
    train, _ = data
    ck = tmp_path / "ck.pt"
    torch.manual_seed(0)
    a = VoxelField(res=8)
    ra = train_field(a, train, **train_settings(steps=12, seed=3, **SMALL))
    torch.manual_seed(0)
    b = VoxelField(res=8)
    train_field(b, train, **train_settings(steps=12, seed=3, checkpoint_path=ck, checkpoint_every=5, **SMALL))
    # A run of the same length that crashes during step 7, after the step-5 checkpoint was written.
    class Crash:
        def on_step(self, snap):
            if snap.step == 6:
                raise RuntimeError("simulated crash")

    torch.manual_seed(0)
    c = VoxelField(res=8)
    mid = tmp_path / "mid.pt"
    with pytest.raises(RuntimeError, match="simulated crash"):
        train_field(c, train, **train_settings(steps=12, seed=3, checkpoint_path=mid, checkpoint_every=5,
                                               callbacks=(Crash(),), **SMALL))
    assert load_checkpoint(mid)["step"] == 5
    torch.manual_seed(123)  # a different global RNG state must not matter after resume
    d = VoxelField(res=8)
    rd = train_field(d, train, **train_settings(steps=12, seed=3, checkpoint_path=mid, resume=True, **SMALL))
    assert torch.equal(a.raw, b.raw)
    assert torch.equal(a.raw, d.raw)
    assert rd.steps == 12 and rd.loss == ra.loss
    assert torch.equal(ra.occupancy.binary, rd.occupancy.binary)


def test_resuming_a_checkpoint_whose_optimiser_does_not_fit_says_so(data, tmp_path):
    """A training checkpoint from another version of the field (its optimiser holds other parameters, as one from
    before the colour-only grid levels got their own table does) is refused in one line, not a torch traceback."""
    from codesign.errors import InputError

    train, _ = data
    ck = tmp_path / "ck.pt"
    train_field(VoxelField(res=8), train, **train_settings(steps=2, seed=3, checkpoint_path=ck, **SMALL))
    st = load_checkpoint(ck)
    st["optimizer"]["param_groups"][0]["params"].append(99)  # one parameter more than this field has
    save_checkpoint(ck, st)
    with pytest.raises(InputError, match="start the training again without resuming"):
        train_field(VoxelField(res=8), train, **train_settings(steps=4, seed=3, checkpoint_path=ck, resume=True, **SMALL))


def test_probe_callback_measures_on_a_training_clock_and_at_the_end():
    """A probe runs at the first step, then once per `every` seconds of training time, and after the last step
    unless that one was just measured; each record carries the step, the training time and what it measured."""
    from codesign.optim.callbacks import ProbeCallback, StepSnapshot, call_end

    seen = []
    probe = ProbeCallback(lambda s: seen.append(s.step) or {"psnr": float(s.step)}, every=1.0)
    snaps = [StepSnapshot(step=i, progress=i / 7, loss=0.0, psnr=0.0, elapsed=0.4 * i, lr=1e-2) for i in range(8)]
    for snap in snaps:
        probe.on_step(snap)
    call_end([probe], snaps[-1])
    assert seen == [0, 3, 6, 7]  # t = 0, 1.2, 2.4, then the end (t = 2.8)
    assert probe.curve[1] == {"elapsed": snaps[3].elapsed, "step": 3, "psnr": 3.0}
    call_end([probe], snaps[-1])  # the last step already measured: no second record
    assert len(probe.curve) == 4
    with pytest.raises(ValueError, match="every"):
        ProbeCallback(lambda s: {}, every=0)


def test_callbacks_get_read_only_snapshots_and_progress(data, tmp_path):
    train, _ = data
    hist = HistoryCallback(every=2)
    log = LoggingCallback(every=3, path=tmp_path / "log.jsonl")
    seen = []

    class Schedule:
        def on_step(self, s):
            seen.append(s.progress)
            with pytest.raises(FrozenInstanceError):
                s.step = 99  # type: ignore[misc]

    res = train_field(VoxelField(res=8), train,
                      **train_settings(steps=7, callbacks=(hist, log, Schedule()), log_every=2, **SMALL))
    assert [r["step"] for r in hist.records] == [0, 2, 4, 6]
    assert seen == sorted(seen) and seen[-1] == pytest.approx(1.0) and seen[0] == pytest.approx(1 / 7)
    lines = (tmp_path / "log.jsonl").read_text().splitlines()
    assert [json.loads(x)["step"] for x in lines] == [0, 3, 6, 6]
    assert {"rgb", "mask"} <= set(hist.records[0]["extras"])
    assert [h["step"] for h in res.history] == [0, 2, 4, 6]
    # lr decays exponentially towards lr * 0.1
    assert hist.records[-1]["lr"] < hist.records[0]["lr"]
    assert hist.records[-1]["lr"] == pytest.approx(0.05 * 0.1 ** (6 / 7), rel=1e-6)


class Shift(nn.Module):
    """Per-view translation of the rays, zero-initialised (a stand-in for the pose plug-in)."""

    def __init__(self, n: int) -> None:
        super().__init__()
        self.delta = nn.Parameter(torch.zeros(n, 3))

    def forward(self, idx, o, d):
        return o + self.delta[idx], d


def test_ray_transform_extra_groups_and_extra_losses(data):
    train, _ = data
    shift = Shift(len(train))
    calls = []

    def depth_loss(batch, out):
        calls.append(("zdepth" in out, "depth" in batch))
        m = batch["mask"] > 0.5
        return 1e-3 * ((out["zdepth"][m] - batch["depth"][m]) ** 2).mean()

    res = train_field(VoxelField(res=8), train, **train_settings(steps=4, ray_transform=shift, extra_losses=(depth_loss,),
                      extra_param_groups=({"params": shift.parameters(), "lr": 1e-3},), **SMALL))
    assert shift.delta.abs().sum() > 0  # the pose group was optimised
    assert calls and all(a and b for a, b in calls)
    assert "extra_0" in res.history[-1]["extras"]


def test_time_budget_and_bad_arguments(data):
    train, _ = data
    res = train_field(VoxelField(res=8), train, **train_settings(max_seconds=0.5, **SMALL))
    assert res.stopped_by == "time" and res.elapsed >= 0.5 and res.steps >= 1
    # Every step evaluates the field somewhere (the toy's rays hit it): the throughput users read is counted.
    assert res.samples >= res.steps and res.samples_per_s == pytest.approx(res.samples / res.elapsed, rel=1e-6)
    with pytest.raises(ValueError, match="steps or max_seconds"):
        train_field(VoxelField(res=8), train)
    with pytest.raises(ValueError, match="resume"):
        train_field(VoxelField(res=8), train, **train_settings(steps=1, resume=True))


def test_atomic_writes_and_checkpoints(tmp_path):
    p = atomic_write_text(tmp_path / "a" / "b.txt", "hello")
    assert p.read_text() == "hello"
    atomic_write_json(tmp_path / "c.json", {"x": [1, 2]})
    assert json.loads((tmp_path / "c.json").read_text()) == {"x": [1, 2]}
    with pytest.raises(ValueError):
        atomic_write_json(tmp_path / "d.json", {"x": float("nan")})
    assert not (tmp_path / "d.json").exists()
    assert [f.name for f in tmp_path.iterdir() if f.name.endswith(".tmp")] == []
    save_checkpoint(tmp_path / "ck.pt", {"w": torch.arange(3), "step": 2})
    ck = load_checkpoint(tmp_path / "ck.pt")
    assert ck["step"] == 2 and torch.equal(ck["w"], torch.arange(3))
    with pytest.raises(FileNotFoundError, match="missing.pt"):
        load_checkpoint(tmp_path / "missing.pt")


def test_grid_field_two_pass_training_and_the_occupancy_grid_carves_empty_space(data):
    from codesign.fields import GridField, GridMLPSpec, GridSpec

    train, held = data
    torch.manual_seed(0)
    field = GridField(aabb=train.aabb, grid=GridSpec(n_levels=4, base_res=4, finest_res=32, log2_table_size=None),
                      mlp=GridMLPSpec(hidden=32))
    res = train_field(field, train, TrainSchedule(steps=150), sampling=RaySettings(batch_rays=512, n_samples=32),
                      occupancy=OccupancySettings(warmup=16, every=8, decay=0.6, resolution=16),
                      output=TrainOutput(progress=False))
    # Measured 21.3 / 21.0 dB on the held-out views and 76% of the cells occupied (the ball fills ~30% of its
    # box; the grid is dilated by one cell); with the slow decay 0.95 nothing is carved after 150 steps.
    assert res.occupancy.occupied_fraction < 0.9
    kw = {k: v for k, v in res.render_kwargs.items() if k != "ndc"}
    with torch.no_grad():
        for i in range(len(held)):
            out = render_image(field, held.intrinsics[i], held.c2w[i], RenderSettings(**kw))
            assert int(out["n_evals_colour"]) < int(out["n_evals"])
            mse = float(((out["rgb"] - held.images[i]) ** 2).mean())
            assert -10 * torch.log10(torch.tensor(mse)) > 19.0
    with pytest.raises(ValueError, match="decay"):
        train_field(field, train, **train_settings(steps=1, occupancy_decay=1.5, **SMALL))


def test_pixel_jitter_casts_each_ray_through_a_random_point_of_its_own_pixel(data):
    train, _ = data
    seen = []

    def observe(batch, out):
        # Project each (jittered) ray back into its view: it must land inside the pixel it was drawn for.
        c2w = train.c2w[batch["view_idx"]]
        d_cam = (batch["dirs"][:, None, :] @ c2w[:, :3, :3]).squeeze(1)  # world -> camera axes (R^T d)
        K = train.intrinsics[0]
        u = K.fx * d_cam[:, 0] / -d_cam[:, 2] + K.cx
        v = K.cy - K.fy * d_cam[:, 1] / -d_cam[:, 2]
        seen.append(torch.stack([u, v], -1) - batch["pixels"].float())
        return out["rgb"].sum() * 0.0

    for jitter in (False, True):
        seen.clear()
        train_field(VoxelField(res=8), train,
                    **train_settings(steps=3, pixel_jitter=jitter, extra_losses=(observe,), **SMALL))
        off = torch.cat(seen)
        if jitter:
            assert bool(((off >= -1e-4) & (off <= 1 + 1e-4)).all())  # inside its own pixel
            assert 0.25 < float(off.std(0).min()) < 0.33  # uniform over the pixel (std 1/sqrt(12) = 0.29)
        else:
            torch.testing.assert_close(off, torch.full_like(off, 0.5), atol=1e-3, rtol=0)


def test_random_background_pins_the_opacity_of_a_black_object_on_black():
    # A black ball on a black background: the colour loss alone cannot tell opaque black from transparent.
    ds = sphere_dataset(n_views=16, res=24, background=(0.0, 0.0, 0.0))
    ds = ds.subset(list(range(16)))
    ds.images.zero_()
    got = {}
    for rb in (False, True):
        torch.manual_seed(0)
        field = VoxelField(res=12)
        res = train_field(field, ds, **train_settings(steps=120, batch_rays=1024, n_samples=32, progress=False, lr=0.05,
                          occupancy=False, mask_loss_weight=0.0, random_background=rb))
        kw = {k: v for k, v in res.render_kwargs.items() if k != "ndc"}
        with torch.no_grad():
            out = render_image(field, ds.intrinsics[3], ds.c2w[3], RenderSettings(**kw))
        m = ds.masks[3] > 0.5
        got[rb] = (float(out["opacity"][m].mean()), float(out["opacity"][~m].mean()))
    assert got[True][0] > 0.9 and got[True][1] < 0.05, got
    assert got[False][0] < 0.5, got  # without it nothing pins the opacity (it stays near its initial value)


def test_a_kernel_build_on_first_use_does_not_count_against_the_training_budget(data, monkeypatch):
    """A new machine compiles the C++ grid and render kernels on first use (about a minute): that happens before
    the training timer starts, so a run with a 1 s budget still trains for about 1 s (stand-in builds: 1 s each)."""
    import time

    from codesign import extensions as _ext
    from codesign.fields.grid import GridField, GridMLPSpec, GridSpec

    calls: dict[str, int] = {}

    def slow_build(what):
        def build(announce=None):
            if what not in calls:
                time.sleep(1.0)
            calls[what] = calls.get(what, 0) + 1
            return None  # no kernel: the pure-PyTorch path

        return build

    monkeypatch.setattr(_ext, "_state", {})
    monkeypatch.setattr(_ext, "load_grid_ext", slow_build("grid"))
    monkeypatch.setattr(_ext, "load_render_ext", slow_build("render"))
    train, _ = data
    field = GridField(aabb=train.aabb, grid=GridSpec(n_levels=2, base_res=4, finest_res=16, log2_table_size=None),
                      mlp=GridMLPSpec(hidden=16))
    t0 = time.perf_counter()
    res = train_field(field, train, **train_settings(max_seconds=1.0, **SMALL))
    wall = time.perf_counter() - t0
    assert set(calls) == {"grid", "render"} and wall >= 3.0
    assert res.stopped_by == "time" and 1.0 <= res.elapsed < 1.5
    assert res.steps >= 3  # it trained during its budget, not only waited for the build


def test_grid_kernel_name_follows_its_source():
    import hashlib

    from codesign import extensions as _ext

    src = (_ext._CSRC / "grid.cpp").read_bytes()
    assert _ext.EXT_NAME == "codesign_fields_grid_" + hashlib.sha1(src).hexdigest()[:12]


def test_grid_kernel_builds_from_a_source_path_no_checkout_owns(tmp_path, monkeypatch):
    """The build compiles a copy of grid.cpp in its own (hash-named) build directory, so two checkouts with the
    same source share one build instead of each rebuilding it when the other loaded it last; the copy is
    written once."""
    from codesign import extensions as _ext

    monkeypatch.setenv("TORCH_EXTENSIONS_DIR", str(tmp_path))
    src = _ext._stable_source()
    assert src.is_relative_to(tmp_path) and _ext.EXT_NAME in src.parts
    assert src.read_bytes() == (_ext._CSRC / "grid.cpp").read_bytes()
    stamp = src.stat().st_mtime_ns
    assert _ext._stable_source() == src and src.stat().st_mtime_ns == stamp


# --- the priors: per-image appearance, depth up to scale and shift ----------------------------------------------


def _views_psnr(res, field, views, with_appearance: bool) -> float:
    """Mean PSNR of ``views`` rendered by ``field`` (through each training image's transform if asked)."""
    kw = {k: v for k, v in res.render_kwargs.items() if k != "ndc"}
    out = []
    with torch.no_grad():
        for i in range(len(views)):
            r = render_image(field, views.intrinsics[i], views.c2w[i], RenderSettings(**kw))
            rgb, op = r["rgb"].reshape(-1, 3), r["opacity"].reshape(-1)
            if with_appearance:
                rgb = res.appearance.composite(torch.full((rgb.shape[0],), i), rgb, op, kw["background"])
            out.append(-10 * torch.log10(((rgb - views.images[i].reshape(-1, 3)) ** 2).mean()))
    return float(torch.stack(out).mean())


def test_appearance_embedding_fits_views_whose_brightness_differs_per_image():
    """Photos under different light: each training image's object is 0.65-1.1x as bright. With per-image
    transforms the field fits every image (its transform takes up the image's brightness, the field keeps
    their mean); without, one field cannot."""
    from scipy.stats import spearmanr

    full = sphere_dataset(n_views=20, res=24)
    train, held = full.subset([i for i in range(20) if i % 5 != 4]), full.subset([4, 9, 14, 19])
    gain = torch.linspace(0.65, 1.1, 16)[torch.randperm(16, generator=torch.Generator().manual_seed(1))]
    train.images = torch.where(train.masks[..., None] > 0.5, train.images * gain[:, None, None, None], train.images)
    held.images = torch.where(held.masks[..., None] > 0.5, held.images * gain.mean(), held.images)
    runs = {}
    for on in (False, True):
        torch.manual_seed(0)
        field = VoxelField(res=16)
        res = train_field(field, train, **train_settings(steps=200, batch_rays=512, n_samples=32, progress=False, lr=0.05,
                          occupancy_warmup=50, appearance_embedding=on))
        runs[on] = (res, field)
    off, on = runs[False], runs[True]
    assert off[0].appearance is None and on[0].appearance.n_images == 16
    # Measured 33.1 dB against 26.9 dB on the training views, each through its own transform.
    assert _views_psnr(*on, train, True) > _views_psnr(*off, train, False) + 4.0
    # Each transform's gain on grey follows the image's brightness, relative to their mean (measured 0.89-1.08x).
    app = on[0].appearance
    eff = app(torch.arange(16), torch.full((16, 3), 0.5)).mean(-1).detach() / 0.5
    assert spearmanr(gain.numpy(), eff.numpy())[0] > 0.85
    assert float((eff * gain.mean() / gain - 1).abs().max()) < 0.2
    assert float(app.matrix.detach().mean(0).abs().max()) < 1e-6  # centred: the field keeps the mean appearance
    # ... so a held-out view at the mean brightness, rendered without a transform, is no worse (25.7 vs 25.1 dB).
    assert _views_psnr(*on, held, False) > _views_psnr(*off, held, False) - 0.3


def test_depth_prior_pins_the_shape_that_four_views_leave_open():
    """Four views of the ball, colour only (no mask loss): the field fits the images with the wrong depth; the
    views' depth maps, given only up to scale and shift (2 d + 1), pull the surface to the ball."""
    full = sphere_dataset(n_views=12, res=24)
    train, held = full.subset(list(range(4))), full.subset(list(range(4, 12)))
    prior = train.subset(list(range(4)))
    prior.depths = torch.where(train.depths > 0, 2.0 * train.depths + 1.0, train.depths)

    def depth_error(weight: float) -> float:
        torch.manual_seed(0)
        field = VoxelField(res=32)
        res = train_field(field, prior, **train_settings(steps=200, batch_rays=512, n_samples=32, progress=False, lr=0.05,
                          occupancy_warmup=50, mask_loss_weight=0.0, depth_prior_weight=weight))
        assert ("depth_prior" in res.history[-1]["extras"]) == (weight > 0)
        kw = {k: v for k, v in res.render_kwargs.items() if k != "ndc"}
        err = []
        with torch.no_grad():
            for i in range(len(held)):
                z = render_image(field, held.intrinsics[i], held.c2w[i], RenderSettings(**kw))["zdepth"]
                m = held.masks[i] > 0.5
                err.append((z[m] - held.depths[i][m]).abs().mean())
        return float(torch.stack(err).mean())

    # Measured: held-out depth error 0.233 m without the prior, 0.129 m with it at weight 10.
    assert depth_error(10.0) < 0.75 * depth_error(0.0)


def test_the_priors_resume_exactly_and_refuse_what_they_cannot_use(data, tmp_path):
    train, _ = data
    kw = dict(steps=10, seed=3, appearance_embedding=True, depth_prior_weight=0.5, **SMALL)
    torch.manual_seed(0)
    a = VoxelField(res=8)
    ra = train_field(a, train, **train_settings(**kw))
    ck = tmp_path / "ck.pt"

    class Crash:
        def on_step(self, snap):
            if snap.step == 6:
                raise RuntimeError("simulated crash")

    torch.manual_seed(0)
    b = VoxelField(res=8)
    with pytest.raises(RuntimeError, match="simulated crash"):
        train_field(b, train, **train_settings(checkpoint_path=ck, checkpoint_every=5, callbacks=(Crash(),), **kw))
    rb = train_field(b, train, **train_settings(checkpoint_path=ck, resume=True, **kw))
    assert torch.equal(a.raw, b.raw) and rb.loss == ra.loss
    assert torch.equal(ra.appearance.matrix, rb.appearance.matrix) and float(ra.appearance.matrix.detach().abs().max()) > 0
    no_depth = train.subset(list(range(len(train))))
    no_depth.depths = None
    with pytest.raises(ValueError, match="depth maps"):
        train_field(VoxelField(res=8), no_depth, **train_settings(steps=1, depth_prior_weight=0.1, **SMALL))
    with pytest.raises(ValueError, match=">= 0"):
        train_field(VoxelField(res=8), train, **train_settings(steps=1, depth_prior_weight=-1.0, **SMALL))
