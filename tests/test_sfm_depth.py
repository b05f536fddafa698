"""Depth at a capture's structure-from-motion keypoints (DS-NeRF): the COLMAP model beside a transforms.json
read by hand (:mod:`codesign.data.colmap_model`), each keypoint's depth along its pixel's ray in the dataset's
frame (``ViewDataset.sfm_depth``), kept through hold-out splits and ``--downscale``, and the loss that makes a
whole-scene field's rays end there (:func:`codesign.optim.priors.keypoint_depth_loss`)."""

from __future__ import annotations

import json
import math
import struct
from pathlib import Path

import numpy as np
import pytest
import torch

from codesign.data.blender import load_transforms, write_transforms
from codesign.data.colmap_model import read_observations, read_points3d
from codesign.data.types import ViewDataset
from codesign.errors import InputError
from codesign.geometry.camera import Intrinsics, pixel_rays
from codesign.optim.priors import keypoint_depth_loss
from tests._toy_scene import look_at

SIZE = 32
CENTRE = np.array([3.0, -1.0, 0.5])  # COLMAP's frame: x_dataset = SCALE (x_colmap - CENTRE)
SCALE = 2.0


def _cameras(n: int = 6, dist: float = 2.0) -> torch.Tensor:
    out = []
    for i in range(n):
        a = 2 * math.pi * i / n
        out.append(look_at(torch.tensor([dist * math.cos(a), dist * math.sin(a), 0.8]), torch.zeros(3)))
    return torch.stack(out)


def _project(X: np.ndarray, T: np.ndarray, K: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Points -> COLMAP pixel positions (top-left corner at 0) and camera z (> 0 in front), OpenGL c2w."""
    cam = (X - T[:3, 3]) @ T[:3, :3]
    z = -cam[:, 2]
    return np.stack([K.fx * cam[:, 0] / z + K.cx, K.fy * -cam[:, 1] / z + K.cy], 1), z


def _capture(folder: Path, fmt: str, error: float = 0.5) -> tuple[Path, np.ndarray, ViewDataset]:
    """A transforms.json of 6 views and a COLMAP model (bin or txt) of 60 points each view sees; returns the
    json, the points in the dataset's frame and the dataset as written."""
    c2w = _cameras()
    K = Intrinsics.from_fov(math.radians(50.0), SIZE, SIZE)
    rng = np.random.default_rng(3)
    pts = rng.uniform(-0.4, 0.4, (60, 3))
    n = len(c2w)
    imgs = torch.from_numpy(rng.random((n, SIZE, SIZE, 3)).astype(np.float32))
    ds = ViewDataset(images=imgs, intrinsics=[K] * n, c2w=c2w, names=[f"v_{i:03d}.png" for i in range(n)])
    path = write_transforms(ds, folder)
    meta = json.loads(path.read_text())
    meta["sfm_normalisation"] = {"centre": CENTRE.tolist(), "scale": SCALE}
    path.write_text(json.dumps(meta))
    colmap = pts / SCALE + CENTRE
    ids = np.arange(len(pts)) * 7 + 100  # ids need not be 1..M
    obs = []
    for T in c2w.double().numpy():
        xy, z = _project(pts, T, K)
        assert (z > 0).all() and (xy > 0).all() and (xy < SIZE).all()
        obs.append(xy)
    sparse = folder / "sparse"
    sparse.mkdir()
    if fmt == "bin":
        buf = [struct.pack("<Q", len(pts))]
        for k, p in enumerate(colmap):
            track = [(i + 1, k) for i in range(n)]
            buf.append(struct.pack("<Q3d3BdQ", ids[k], *p, 1, 2, 3, error, len(track))
                       + b"".join(struct.pack("<ii", *t) for t in track))
        (sparse / "points3D.bin").write_bytes(b"".join(buf))
        buf = [struct.pack("<Q", n)]
        for i, xy in enumerate(obs):
            rows = [(x, y, int(ids[k])) for k, (x, y) in enumerate(xy)] + [(1.0, 2.0, -1)]  # one unmatched keypoint
            buf.append(struct.pack("<i4d3di", i + 1, 1, 0, 0, 0, 0, 0, 0, 1) + f"v_{i:03d}.png".encode() + b"\0"
                       + struct.pack("<Q", len(rows)) + b"".join(struct.pack("<ddq", *r) for r in rows))
        (sparse / "images.bin").write_bytes(b"".join(buf))
    else:
        (sparse / "points3D.txt").write_text("# 3D point list\n" + "".join(
            f"{ids[k]} {p[0]} {p[1]} {p[2]} 1 2 3 {error} 1 {k}\n" for k, p in enumerate(colmap)))
        lines = ["# Image list"]
        for i, xy in enumerate(obs):
            lines.append(f"{i + 1} 1 0 0 0 0 0 0 1 v_{i:03d}.png")
            lines.append(" ".join(f"{x} {y} {ids[k]}" for k, (x, y) in enumerate(xy)) + " 1.0 2.0 -1")
        (sparse / "images.txt").write_text("\n".join(lines) + "\n")
    return path, pts, ds


@pytest.mark.parametrize("fmt", ["bin", "txt"])
def test_keypoint_depths_lie_on_their_pixel_rays(fmt, tmp_path):
    path, pts, _ = _capture(tmp_path / "ds", fmt)
    ds = load_transforms(path)
    kp = ds.sfm_depth
    assert kp is not None and kp.shape == (6 * 60, 4)  # every point in every view; the unmatched keypoint dropped
    for view, u, v, t in kp.tolist():
        o, d = pixel_rays(ds.intrinsics[int(view)], ds.c2w[int(view)], torch.tensor([[u + 0.5, v + 0.5]]))
        X = o[0].double() + t * d[0].double()
        near = np.linalg.norm(pts - X.numpy(), axis=1).min()
        assert near < 1.5 * t / ds.intrinsics[0].fx  # within about a pixel of a true point, at its distance


def test_keypoints_follow_hold_out_splits_and_downscale(tmp_path):
    path, _, _ = _capture(tmp_path / "ds", "bin")
    ds = load_transforms(path)
    sub = ds.subset([4, 1])
    assert sub.sfm_depth[:, 0].unique().tolist() == [0.0, 1.0]
    assert torch.equal(sub.sfm_depth[sub.sfm_depth[:, 0] == 0, 1:], ds.sfm_depth[ds.sfm_depth[:, 0] == 4, 1:])
    half = load_transforms(path, downscale=2)
    full = ds.sfm_depth
    assert torch.equal(half.sfm_depth[:, 1:3], torch.floor(full[:, 1:3] / 2))  # pixel positions halve, depths stay
    assert torch.allclose(half.sfm_depth[:, 3], full[:, 3])


def test_badly_triangulated_points_and_captures_without_a_model(tmp_path):
    path, _, _ = _capture(tmp_path / "bad", "txt", error=3.0)  # every point's reprojection error above 2 px
    assert load_transforms(path).sfm_depth is None
    c2w = _cameras()
    K = Intrinsics.from_fov(math.radians(50.0), SIZE, SIZE)
    plain = write_transforms(ViewDataset(images=torch.zeros(6, SIZE, SIZE, 3), intrinsics=[K] * 6, c2w=c2w,
                                         names=[f"v_{i}.png" for i in range(6)]), tmp_path / "plain")
    assert load_transforms(plain).sfm_depth is None


def test_truncated_model_files_are_one_clear_error(tmp_path):
    path, _, _ = _capture(tmp_path / "ds", "bin")
    f = path.parent / "sparse" / "images.bin"
    f.write_bytes(f.read_bytes()[:100])
    with pytest.raises(InputError, match="not a COLMAP images.bin"):
        read_observations(f)
    p = path.parent / "sparse" / "points3D.bin"
    p.write_bytes(p.read_bytes()[:60])
    with pytest.raises(InputError, match="not a COLMAP points3D.bin"):
        read_points3d(p)


def test_loss_is_least_when_the_ray_ends_at_the_keypoint():
    t = torch.linspace(0.0, 4.0, 65)[None].repeat(3, 1)
    mid = 0.5 * (t[:, 1:] + t[:, :-1])
    target = torch.tensor([2.0, 2.0, 2.0])

    def bump(at: float, width: float) -> torch.Tensor:
        w = torch.exp(-0.5 * ((mid[0] - at) / width) ** 2)
        return 0.95 * w / w.sum()

    at_point, behind, smeared = bump(2.0, 0.04), bump(3.0, 0.04), bump(2.0, 0.5)
    losses = [float(keypoint_depth_loss(t[:1], w[None], target[:1])) for w in (at_point, behind, smeared)]
    assert losses[0] < losses[2] < losses[1]
    # Its gradient moves weight from free space in front of the point onto it.
    w = torch.full((1, 64), 0.9 / 64, requires_grad=True)
    keypoint_depth_loss(t[:1], w, target[:1]).backward()
    assert float(w.grad[0, 32]) < float(w.grad[0, 10]) <= 0.0
    # A target beyond every bin carries no loss.
    assert float(keypoint_depth_loss(t[:1], at_point[None], torch.tensor([9.0]))) == 0.0


def test_whole_scene_training_ends_the_keypoints_rays_at_their_points(tmp_path):
    """Random photos (no consistent geometry to find): with the keypoint loss the rays through the keypoints
    end near their points; without it they do not."""
    from codesign.fields.grid import GridField, GridSpec
    from codesign.optim.train import (LossSettings, OccupancySettings, RaySettings, TrainOutput, TrainSchedule,
                                      train_field)
    from codesign.render.contraction import contraction_box
    from codesign.render.renderer import RenderSettings, render_rays

    path, _, _ = _capture(tmp_path / "ds", "bin")
    ds = load_transforms(path)
    box = contraction_box(torch.tensor([[-0.4] * 3, [0.4] * 3]), ds.c2w[:, :3, 3])
    kp = ds.sfm_depth
    errors = {}
    for weight in (0.0, 0.1):
        torch.manual_seed(0)
        field = GridField(aabb=box, grid=GridSpec(n_levels=4, finest_res=64, log2_table_size=14, backend="torch"),
                          contraction="linf")
        res = train_field(field, ds, TrainSchedule(steps=60, seed=0), sampling=RaySettings(batch_rays=128, n_samples=32),
                          occupancy=OccupancySettings(enabled=False), losses=LossSettings(sfm_depth_weight=weight),
                          output=TrainOutput(progress=False))
        assert ("sfm_depth" in res.history[-1]["extras"]) == (weight > 0)
        o, d = [], []
        for view, u, v, _ in kp.tolist():
            oo, dd = pixel_rays(ds.intrinsics[int(view)], ds.c2w[int(view)], torch.tensor([[u + 0.5, v + 0.5]]))
            o.append(oo[0])
            d.append(dd[0])
        kw = {k: v for k, v in res.render_kwargs.items() if k not in ("ndc",)}
        with torch.no_grad():
            out = render_rays(torch.stack(o), torch.stack(d), field, RenderSettings(**kw))
        depth = out["depth"] / out["opacity"].clamp_min(1e-6)
        errors[weight] = float(((depth - kp[:, 3]).abs() / kp[:, 3]).median())
    # Within the bins' resolution (16 bins across the box, ~0.25 of the points' distance) against off by far.
    assert errors[0.1] < 0.3 and errors[0.0] > 1.0
