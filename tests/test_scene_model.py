"""Object-only or whole scene, decided by the data (issue 21 item 2).

Scene contraction (:mod:`codesign.render.contraction`: L-inf, the box kept, everything else inside ``|y| < 2``),
the samples out to far distances (linear inside the box, linear in disparity beyond), the occupancy grid in
contracted space, the fields' ``contraction`` option, the choice of scene model from the data and its
override (``--object-only`` without masks: exit 2, one line), and a whole-scene run whose background is
modelled (opaque) and whose checkpoint reloads to the same renders.
"""

from __future__ import annotations

import json
from dataclasses import replace
import math

import pytest
import torch

from codesign import cli
from codesign.base_field import BaseModel, composite_over_background, load_base, resolve_scene_model, save_base
from codesign.data.blender import write_transforms
from codesign.data.types import ViewDataset
from codesign.errors import InputError
from codesign.fields import GridField, GridSpec, NerfLayers, NerfMLP
from codesign.geometry.camera import Intrinsics, pixel_rays
from codesign.render.contraction import (contract, contracted_bins, contraction_box, distortion_loss, sampler_coordinate,
                                         uncontract, world_length_scale)
from codesign.render.occupancy import OccupancyGrid
from codesign.render.renderer import RenderSettings, render_image, render_rays
from tests._toy_scene import look_at, sphere_dataset
from tests._unchecked import unchecked

BOX = torch.tensor([[-1.0, -2.0, -0.5], [1.0, 2.0, 1.5]])


# ------------------------------------------------------------------------------------------------ contraction


def test_contraction_keeps_the_box_and_squeezes_the_rest_into_the_cube():
    g = torch.Generator().manual_seed(1)
    inside = BOX[0] + torch.rand(500, 3, generator=g) * (BOX[1] - BOX[0])
    y_in = contract(inside, BOX)
    centre, half = BOX.mean(0), (BOX[1] - BOX[0]) / 2
    assert torch.allclose(y_in, (inside - centre) / half, atol=1e-6)  # the box: normalised, not bent
    far = torch.randn(500, 3, generator=g) * 50.0
    y = contract(far, BOX)
    assert bool((y.abs().amax(-1) < 2.0).all()) and bool((y.abs().amax(-1) >= 0.0).all())
    assert torch.allclose(uncontract(y, BOX), far, rtol=1e-3, atol=1e-3)
    # Along a ray out of the box the L-inf norm is 2 - 1/|u|: continuous at the box's face, 2 at infinity.
    u = torch.tensor([1.0, 1.5, 4.0, 1e6])
    pts = centre + (u[:, None] * torch.tensor([1.0, 0.3, -0.2])) * half
    assert torch.allclose(contract(pts, BOX).abs().amax(-1), 2.0 - 1.0 / u, atol=1e-5)


def test_world_length_scale_is_the_radial_stretch():
    # d|u|/d|y| by finite differences along a radius, against world_length_scale.
    y = torch.tensor([[0.5, 0.0, 0.0], [1.2, 0.3, 0.0], [1.9, -1.0, 0.5]])
    box = torch.tensor([[-1.0] * 3, [1.0] * 3])
    eps = 1e-4
    r = y.abs().amax(-1, keepdim=True)
    du = (uncontract(y * (r + eps) / r, box) - uncontract(y * (r - eps) / r, box)).abs().amax(-1) / (2 * eps)
    assert torch.allclose(du, world_length_scale(y), rtol=1e-2)


def test_contracted_bins_linear_in_the_box_then_linear_in_disparity():
    o = torch.zeros(3, 3)
    d = torch.nn.functional.normalize(torch.tensor([[1.0, 0.2, 0.1], [0.0, 1.0, 0.0], [-0.3, 0.0, 1.0]]), dim=-1)
    box = torch.tensor([[-1.0] * 3, [1.0] * 3])
    t, hit = contracted_bins(o, d, near=0.1, far=500.0, n_samples=16, box=box)
    assert bool(hit.all()) and t.shape == (3, 17)
    assert bool((t[:, 1:] > t[:, :-1]).all()) and torch.allclose(t[:, 0], torch.full((3,), 0.1))
    assert torch.allclose(t[:, -1], torch.full((3,), 500.0))
    exit_t = 1.0 / d.abs().amax(-1)  # where each ray leaves the unit cube
    assert torch.allclose(t[:, 8], exit_t, atol=1e-5)
    step = t[:, 1:9] - t[:, :8]
    assert torch.allclose(step, step[:, :1].expand(-1, 8), atol=1e-5)  # linear in distance
    disp = 1.0 / t[:, 8:]
    dstep = disp[:, 1:] - disp[:, :-1]
    assert torch.allclose(dstep, dstep[:, :1].expand(-1, 8), atol=1e-6)  # linear in disparity
    g = torch.Generator().manual_seed(0)
    tp, _ = contracted_bins(o, d, near=0.1, far=500.0, n_samples=16, box=box, perturb=True, generator=g)
    assert bool((tp[:, 1:] >= tp[:, :-1]).all()) and bool((tp >= 0.1 - 1e-6).all() & (tp <= 500.0 + 1e-3).all())
    assert not torch.allclose(tp, t)


def test_sampler_coordinate_inverts_the_bins_and_distortion_prefers_compact_weights():
    o = torch.tensor([[0.0, 0.0, 0.0], [0.3, -0.2, 0.1]])
    d = torch.nn.functional.normalize(torch.tensor([[1.0, 0.5, 0.0], [0.0, 0.0, -1.0]]), dim=-1)
    box = torch.tensor([[-1.0] * 3, [1.0] * 3])
    t, _ = contracted_bins(o, d, near=0.05, far=300.0, n_samples=10, box=box)
    s = sampler_coordinate(t, o, d, near=0.05, far=300.0, box=box)
    assert torch.allclose(s, torch.linspace(0, 1, 11).expand(2, -1), atol=1e-5)
    compact = torch.zeros(2, 10)
    compact[:, 3] = 1.0
    spread = torch.full((2, 10), 0.1)
    assert float(distortion_loss(s, compact)) == pytest.approx(1.0 / 30.0, rel=1e-4)  # 1/3 * w^2 * width
    assert float(distortion_loss(s, spread)) > 5 * float(distortion_loss(s, compact))
    # Against the O(S^2) definition.
    m = 0.5 * (s[:, 1:] + s[:, :-1])
    w = torch.rand(2, 10)
    ref = ((w[:, :, None] * w[:, None, :] * (m[:, :, None] - m[:, None, :]).abs()).sum((1, 2))
           + (w * w * (s[:, 1:] - s[:, :-1])).sum(-1) / 3).mean()
    assert float(distortion_loss(s, w)) == pytest.approx(float(ref), rel=1e-5)


def test_contraction_box_holds_the_scene_box_and_the_cameras():
    scene = torch.tensor([[-0.2] * 3, [0.2] * 3])
    cams = torch.tensor([[1.0, 0.0, 0.3], [-0.9, 0.5, 0.8], [0.0, -1.1, 0.2]])
    box = contraction_box(scene, cams)
    pts = torch.cat([scene, cams])
    assert bool(((pts >= box[0]) & (pts <= box[1])).all())
    assert float((box[1] - box[0]).max()) < 2.5


# ------------------------------------------------------------------------------ occupancy grid and fields


def test_contracted_occupancy_grid_keeps_a_far_faint_wall_and_carves_empty_space():
    box = torch.tensor([[-1.0] * 3, [1.0] * 3])

    def wall(x):  # a thin, faint shell 20 box half-sides out: little density, but a long stretch of it
        r = x.abs().amax(-1)
        return 0.05 * ((r > 15.0) & (r < 40.0)).float()

    grid = OccupancyGrid(box, resolution=32, contraction="linf")
    grid.update(wall)
    pts = torch.tensor([[25.0, 3.0, 0.0], [0.0, 0.0, 0.0], [3.0, 0.0, 0.0]])
    assert grid.query(pts).tolist() == [True, False, False]
    # The object-only grid over the same box never holds a point outside it.
    plain = OccupancyGrid(box, resolution=32)
    plain.update(wall)
    assert plain.query(pts).tolist() == [False, False, False]


@pytest.mark.parametrize("kind", ["grid", "mlp"])
def test_contracted_fields_have_density_beyond_the_box(kind):
    box = torch.tensor([[-0.5] * 3, [0.5] * 3])
    far = torch.tensor([[3.0, 0.0, 0.0], [0.0, -40.0, 2.0]])
    d = torch.nn.functional.normalize(torch.ones(2, 3), dim=-1)
    if kind == "grid":
        plain, whole = (GridField(aabb=box, grid=GridSpec(n_levels=4, finest_res=32, backend="torch"), contraction=c)
                         for c in (None, "linf"))
    else:
        plain, whole = (NerfMLP(aabb=box, layers=NerfLayers(width=16, n_layers=2, skips=()), contraction=c)
                         for c in (None, "linf"))
    assert bool((plain(far, d)[0] == 0).all())
    s, rgb = whole(far, d)
    assert bool((s > 0).all()) and bool(torch.isfinite(rgb).all())
    with unchecked(), pytest.raises(ValueError, match="contraction"):
        GridField(aabb=box, contraction="l2")  # type: ignore[arg-type]


# ------------------------------------------------------------------------------------- choice of scene model


def _capture(n: int = 8, res: int = 8, masks: bool = False, ndc: bool = False) -> ViewDataset:
    views = sphere_dataset(n_views=n, res=res, dist=2.0)
    return ViewDataset(images=views.images, intrinsics=views.intrinsics, c2w=views.c2w, names=views.names,
                       masks=views.masks if masks else None, aabb=views.aabb, ndc=ndc, background=views.background)


def test_the_data_decides_object_whole_or_ndc():
    assert resolve_scene_model("auto", None).kind == "object"  # a scene file
    assert resolve_scene_model("auto", _capture(masks=True)).kind == "object"
    assert resolve_scene_model("auto", _capture(ndc=True)).kind == "ndc"
    whole = resolve_scene_model("auto", _capture())
    assert whole.kind == "whole" and whole.contraction == "linf" and whole.reason == "(no masks)"
    cams = _capture().c2w[:, :3, 3]
    assert bool(((cams >= whole.box[0]) & (cams <= whole.box[1])).all())
    line = whole.describe()
    assert line.startswith("scene model: whole scene") and "L-inf" in line and "\n" not in line
    assert whole.as_metrics()["scene.model"] == "whole" and len(whole.as_metrics()["scene.contraction_box.min"]) == 3
    forced = resolve_scene_model("whole", _capture(masks=True))
    assert forced.kind == "whole" and forced.reason == "(--whole-scene)"
    assert resolve_scene_model("whole", _capture(ndc=True)).kind == "whole"
    with pytest.raises(InputError, match="photos2dataset .* --auto-masks"):
        resolve_scene_model("object", _capture())
    with pytest.raises(InputError, match="for captures"):
        resolve_scene_model("whole", None)


def test_photos_with_masks_are_composited_over_the_background_for_the_object_field():
    synth = _capture(masks=True)  # rendered over the background colour already: left exactly as it is
    same, done = composite_over_background(synth)
    assert not done and same.images is synth.images
    room = synth.images.clone()
    outside = synth.masks < 0.5
    room[outside] = torch.tensor([0.2, 0.6, 0.3])  # a photo: the room behind the object
    photo = ViewDataset(images=room, intrinsics=synth.intrinsics, c2w=synth.c2w, masks=synth.masks,
                        names=synth.names, aabb=synth.aabb, background=synth.background)
    out, done = composite_over_background(photo)
    assert done and torch.allclose(out.images, synth.images, atol=1e-6)


def test_object_only_without_masks_is_exit_2_one_line(tmp_path, capsys):
    path = write_transforms(_capture(), tmp_path / "ds")
    rc = cli.main(["train", str(path), "--out", str(tmp_path / "run"), "--steps", "1", "--object-only"])
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert rc == 2 and len(err) == 1 and err[0].startswith("codesign: error: "), err
    assert "no masks" in err[0] and "--auto-masks" in err[0] and "mask_path" in err[0]
    assert not (tmp_path / "run").exists()


# ------------------------------------------------------------------------------------- a whole-scene run


def _room_views(n: int, res: int) -> ViewDataset:
    """A small ball inside a far, textured room (a cube 6 units out): every ray ends on something."""
    K = Intrinsics.from_fov(math.radians(60.0), res, res)
    imgs, c2ws = [], []
    for i in range(n):
        a = 2 * math.pi * i / n
        eye = torch.tensor([1.5 * math.cos(a), 1.5 * math.sin(a), 0.4])
        c2w = look_at(eye)
        o, d = pixel_rays(K, c2w)
        t_wall = ((6.0 - o * d.sign()) / d.abs().clamp_min(1e-9)).amin(-1)  # where the ray meets the room
        p = o + t_wall[..., None] * d
        wall = 0.5 + 0.4 * torch.stack([torch.sin(2 * p[..., 0]), torch.cos(3 * p[..., 1]), torch.sin(p[..., 2])], -1)
        b = (o * d).sum(-1)
        disc = b * b - ((o * o).sum(-1) - 0.3**2)
        imgs.append(torch.where((disc > 0)[..., None], torch.tensor([0.9, 0.2, 0.1]), wall))
        c2ws.append(c2w)
    return ViewDataset(images=torch.stack(imgs).float(), intrinsics=[K] * n, c2w=torch.stack(c2ws),
                       names=[f"v_{i:03d}.png" for i in range(n)], aabb=torch.tensor([[-0.4] * 3, [0.4] * 3]))


def test_whole_scene_run_models_the_room_and_reloads_the_same(tmp_path, capsys, one_thread):
    views = _room_views(10, 16)
    path = write_transforms(views, tmp_path / "ds")
    rc = cli.main(["train", str(path), "--out", str(tmp_path / "run"), "--steps", "80", "--no-video", "--seed", "0",
                   "--set", "train.batch_rays=512", "--set", "train.n_samples=32"])
    err = capsys.readouterr().err
    assert rc == 0, err
    lines = [ln for ln in err.splitlines() if "scene model:" in ln]
    assert len(lines) == 1 and "whole scene" in lines[0] and "(no masks)" in lines[0]
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert m["scene"]["model"] == "whole" and m["scene"]["contraction"] == "linf"
    assert (m["train"]["batch_rays"], m["train"]["n_samples"]) == (512, 32)  # as set, not the whole-scene defaults
    base, aabb = load_base(tmp_path / "run" / "checkpoints" / "base.pt")
    assert base.n_samples == 32
    assert base.contraction == "linf" and base.occupancy is not None and base.occupancy.contraction == "linf"
    assert torch.allclose(aabb, torch.tensor([m["scene"]["contraction_box"]["min"], m["scene"]["contraction_box"]["max"]]))
    kw = {"aabb": aabb, "near": 0.0, "far": 1e6, **base.renderer_kwargs()}
    assert kw["far"] == pytest.approx(100.0 * float((aabb[1] - aabb[0]).max()))
    out = render_image(base.field, views.intrinsics[0], views.c2w[0], RenderSettings(**kw))
    # The walls are modelled, not painted: rays that never meet the scene box end opaque on the room.
    o, d = pixel_rays(views.intrinsics[0], views.c2w[0])
    from codesign.geometry.rays import ray_aabb

    _, _, hits_box = ray_aabb(o.reshape(-1, 3), d.reshape(-1, 3), views.aabb)
    assert float(out["opacity"].reshape(-1)[~hits_box].mean()) > 0.9
    # Held-out views (0 and 8) score well above the best constant colour (the training views' mean, ~11 dB).
    mean = views.images[[i for i in range(len(views)) if i % 8]].reshape(-1, 3).mean(0)
    const = max(float(-10 * torch.log10(((views.images[i] - mean) ** 2).mean())) for i in (0, 8))
    assert m["heldout"]["psnr_full"] > const + 2.5, (m["heldout"]["psnr_full"], const)
    # The checkpoint renders what the trained run scored: codesign evaluate re-scores the same.
    assert cli.main(["evaluate", str(tmp_path / "run")]) == 0
    ev = json.loads((tmp_path / "run" / "metrics.json").read_text())["evaluate"]
    assert ev["psnr_full"] == pytest.approx(m["heldout"]["psnr_full"], abs=1e-3)
    # save_base / load_base round trip: bit-exact renders.
    save_base(tmp_path / "again.pt", base, aabb)
    again, _ = load_base(tmp_path / "again.pt")
    assert isinstance(again, BaseModel)
    out2 = render_image(again.field, views.intrinsics[0], views.c2w[0], RenderSettings(**{**kw, **again.renderer_kwargs()}))
    assert torch.equal(out["rgb"], out2["rgb"])


def test_object_path_renders_unchanged_without_contraction():
    """The object-only path: a field without contraction, rendered without a contraction box, is the same
    computation as before the option existed (stratified bins clipped to the box; no extra keys)."""
    box = torch.tensor([[-0.5] * 3, [0.5] * 3])
    f = GridField(aabb=box, grid=GridSpec(n_levels=4, finest_res=32, backend="torch"))
    o = torch.tensor([[0.0, 0.0, 2.0]]).expand(4, 3).contiguous()
    d = torch.nn.functional.normalize(torch.tensor([[0.0, 0.0, -1.0], [0.1, 0.0, -1.0], [0.0, 0.2, -1.0],
                                                    [0.9, 0.0, -1.0]]), dim=-1)
    a = render_rays(o, d, f, RenderSettings(near=0.0, far=10.0, aabb=box, n_samples=16))
    b = render_rays(o, d, f, RenderSettings(near=0.0, far=10.0, aabb=box, n_samples=16, contraction_box=None))
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert f.contraction is None and BaseModel(f, "fast", None, 64, 0).renderer_kwargs().keys() == {
        "n_samples", "n_importance", "occupancy"}


def test_whole_scene_run_of_a_capture_with_masks_is_rescored_as_trained(tmp_path, one_thread):
    """--whole-scene on a capture that has masks trains on the images, masks ignored; codesign evaluate scores
    the views the same way (not inside the masks), so it reproduces the run's held-out figures."""
    views = _room_views(10, 16)
    masks = []
    for c2w in views.c2w:  # the ball's silhouette
        o, d = pixel_rays(views.intrinsics[0], c2w)
        b = (o * d).sum(-1)
        masks.append((b * b - ((o * o).sum(-1) - 0.3**2) > 0).float())
    path = write_transforms(replace(views, masks=torch.stack(masks)), tmp_path / "ds")
    assert cli.main(["train", str(path), "--out", str(tmp_path / "run"), "--steps", "20", "--no-video", "--seed", "0",
                     "--whole-scene", "--set", "train.batch_rays=256", "--set", "train.n_samples=16", "-q"]) == 0
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert m["scene"]["model"] == "whole"
    assert cli.main(["evaluate", str(tmp_path / "run"), "-q"]) == 0
    ev = json.loads((tmp_path / "run" / "metrics.json").read_text())["evaluate"]
    assert ev["psnr_object"] == pytest.approx(m["heldout"]["psnr"], abs=1e-3)
    assert ev["psnr_full"] == pytest.approx(m["heldout"]["psnr_full"], abs=1e-3)
