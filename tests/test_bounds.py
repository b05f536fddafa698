"""Scene bounds from the data (:mod:`codesign.data.bounds`) and the real-capture protocol of ``codesign train``.

Bounds are read from every format that carries one (``aabb``, instant-ngp's ``aabb_scale``, ``scene_box``,
nerfstudio's dataparser transform, LLFF's ``poses_bounds.npy``), else estimated from the cameras and the
structure-from-motion points; cameras that all look away from the box are one clear error. The protocol:
``--downscale`` scales images and intrinsics together, every 8th view of a capture is held out, and the run
writes the box, the whole-image PSNR/SSIM and a path video.
"""

from __future__ import annotations

import json
import math
import struct
from pathlib import Path

import numpy as np
import pytest
import torch

from codesign import cli
from codesign.base_field import split_views
from codesign.data import bounds as B
from codesign.data.blender import load_transforms, write_transforms
from codesign.data.llff import write_poses_bounds
from codesign.data.types import ViewDataset
from codesign.errors import InputError
from codesign.geometry.camera import Intrinsics
from codesign.scene import source_dataset
from tests._toy_scene import look_at, sphere_dataset
from tests.data_factories import write_llff, write_transforms_dataset


def _ring(n: int, centre=(0.0, 0.0, 0.0), dist: float = 5.5, away: bool = False) -> torch.Tensor:
    """(n, 4, 4) OpenGL cameras on a tilted ring about ``centre`` at ``dist``, looking at it (or away)."""
    c = torch.tensor(centre, dtype=torch.float32)
    out = []
    for i in range(n):
        a = 2 * math.pi * i / n
        eye = c + dist * torch.tensor([math.cos(a) * 0.9, math.sin(a) * 0.9, 0.43])
        T = look_at(eye, c)
        if away:
            T[:3, 0], T[:3, 2] = -T[:3, 0], -T[:3, 2]  # turned round: looks from the centre outwards
        out.append(T)
    return torch.stack(out)


def _dataset(c2w: torch.Tensor, size: int = 8, fov_deg: float = 40.0, aabb=None) -> ViewDataset:
    n = len(c2w)
    K = Intrinsics.from_fov(math.radians(fov_deg), size, size)
    rng = np.random.default_rng(0)
    imgs = torch.from_numpy((rng.integers(0, 256, (n, size, size, 3)) / 255.0).astype(np.float32))
    return ViewDataset(images=imgs, intrinsics=[K] * n, c2w=c2w, names=[f"v_{i:03d}.png" for i in range(n)], aabb=aabb)


def _write(ds: ViewDataset, folder: Path, **keys) -> Path:
    path = write_transforms(ds, folder)
    meta = json.loads(path.read_text())
    meta.update(keys)
    path.write_text(json.dumps(meta))
    return path


# ------------------------------------------------------------------------------------------ bounds in the file


def test_aabb_key_is_read_and_kept(tmp_path):
    box = [[-0.3, -0.2, -0.1], [0.3, 0.2, 0.4]]
    path = _write(_dataset(_ring(6, dist=1.0)), tmp_path / "ds", aabb=box)
    ds = load_transforms(path)
    assert torch.allclose(ds.aabb, torch.tensor(box)) and ds.aabb_source == "from transforms.json 'aabb'"
    got = B.resolve_scene_box(ds, path)
    assert torch.equal(got.aabb, ds.aabb)
    assert got.describe().startswith("scene box [-0.3..0.3] x [-0.2..0.2] x [-0.1..0.4] from transforms.json 'aabb'")


def test_instant_ngp_aabb_scale_is_the_cube_about_its_shifted_centre(tmp_path):
    # instant-ngp: q = p * scale + offset, box = cube of side aabb_scale about (0.5, 0.5, 0.5) in q.
    meta = {"aabb_scale": 4, "scale": 0.25, "offset": [0.5, 1.0, 0.5]}
    path = _write(_dataset(_ring(6, dist=3.0)), tmp_path / "ds", **meta)
    ds = load_transforms(path)
    assert torch.allclose(ds.aabb, torch.tensor([[-8.0, -10.0, -8.0], [8.0, 6.0, 8.0]]))
    q = ds.aabb.double() * 0.25 + torch.tensor([0.5, 1.0, 0.5], dtype=torch.float64)
    assert torch.allclose(q, torch.tensor([[-1.5] * 3, [2.5] * 3], dtype=torch.float64))  # 0.5 -/+ aabb_scale / 2
    assert "aabb_scale" in ds.aabb_source and "instant-ngp" in ds.aabb_source
    # Only aabb_scale: instant-ngp's defaults, scale 0.33 and offset 0.5 (aabb_scale 1: its unit cube).
    only = B.box_from_instant_ngp({"aabb_scale": 1}, "t.json")
    assert torch.allclose(only, torch.tensor([[-0.5 / 0.33] * 3, [0.5 / 0.33] * 3]))


@pytest.mark.parametrize("value", [{"aabb": [[-1, -2, -3], [1, 2, 3]], "near": 0.1, "collider_type": "box"},
                                   [[-1, -2, -3], [1, 2, 3]]], ids=["sdfstudio-dict", "bare-list"])
def test_scene_box_key(value, tmp_path):
    ds = load_transforms(_write(_dataset(_ring(6, dist=6.0)), tmp_path / "ds", scene_box=value))
    assert torch.equal(ds.aabb, torch.tensor([[-1.0, -2, -3], [1, 2, 3]])) and "'scene_box'" in ds.aabb_source


def test_nerfstudio_transform_and_scale_map_its_region_back():
    a = math.radians(30)
    R = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
    T = np.concatenate([R, [[0.5], [-1.0], [2.0]]], axis=1)
    meta = {"transform": T.tolist(), "scale": 0.5, "scene_scale": 1.0}
    box = B.box_from_nerfstudio(meta, "dataparser_transforms.json").double().numpy()
    # Every corner of [-1, 1]^3 in nerfstudio's frame, mapped back (x = R^T (x_ns / scale - t)), is inside the
    # box, and the box is the tightest such: each face is touched by some corner.
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64)
    back = (corners / 0.5 - T[:, 3]) @ R
    assert (back >= box[0] - 1e-5).all() and (back <= box[1] + 1e-5).all()
    assert np.allclose(back.min(0), box[0], atol=1e-5) and np.allclose(back.max(0), box[1], atol=1e-5)
    # instant-ngp's 'scale' is not mistaken for nerfstudio's when a 'transform' is there, and vice versa.
    assert B.box_from_instant_ngp(meta, "t") is None and B.box_from_nerfstudio({"scale": 0.33}, "t") is None


@pytest.mark.parametrize("bad, what", [({"aabb": [[1, 1, 1], [0, 0, 0]]}, "aabb"),
                                       ({"aabb_scale": -2}, "aabb_scale"),
                                       ({"scene_box": {"near": 1}}, "scene_box.aabb"),
                                       ({"aabb_scale": 2, "offset": [0.5, 0.5]}, "offset")])
def test_a_malformed_bound_is_one_line_saying_which_key(bad, what, tmp_path):
    path = _write(_dataset(_ring(6, dist=3.0)), tmp_path / "ds", **bad)
    with pytest.raises(InputError) as err:
        load_transforms(path)
    msg = str(err.value)
    assert what in msg and "transforms.json" in msg and "\n" not in msg


# ------------------------------------------------------------------------------------------------- LLFF bounds


def test_llff_capture_lives_in_the_ndc_cube(tmp_path):
    scene, ds = source_dataset(write_llff(tmp_path / "llff", n=9, size=16), None, None, quiet=True)
    assert ds.ndc and torch.equal(ds.aabb, torch.tensor(B.NDC_BOX)) and "NDC cube" in ds.aabb_source
    assert "poses_bounds.npy" in ds.aabb_source


def test_box_from_near_far_holds_every_frustum_between_its_bounds():
    K = Intrinsics(fx=10.0, fy=10.0, cx=5.0, cy=4.0, width=10, height=8)  # half-widths 0.5 x 0.4 at depth 1
    c2w = torch.eye(4)[None]
    box = B.box_from_near_far(c2w, [K], torch.tensor([[1.0, 3.0]]))
    assert torch.allclose(box, torch.tensor([[-1.5, -1.2, -3.0], [1.5, 1.2, -1.0]]))


def test_poses_bounds_beside_a_transforms_json_gives_the_box(tmp_path):
    c2w = _ring(8, dist=2.0)
    path = _write(_dataset(c2w), tmp_path / "ds")
    write_poses_bounds(c2w, [8, 8, 11.0], torch.tensor([[1.5, 2.5]] * 8), tmp_path / "ds" / "poses_bounds.npy")
    _, ds = source_dataset(path, None, None, quiet=True)
    assert "poses_bounds.npy" in ds.aabb_source
    want = B.box_from_near_far(c2w, ds.intrinsics, torch.tensor([[1.5, 2.5]] * 8))
    assert torch.allclose(ds.aabb, want, atol=1e-5)
    # Other poses in the bounds file (not this capture's): ignored, the box is estimated instead.
    write_poses_bounds(c2w * 2, [8, 8, 11.0], torch.tensor([[1.5, 2.5]] * 8), tmp_path / "ds" / "poses_bounds.npy")
    _, ds2 = source_dataset(path, None, None, quiet=True)
    assert "estimated" in ds2.aabb_source


# ------------------------------------------------------------------------------------------------- estimates


def test_box_estimated_from_cameras_five_units_away(tmp_path):
    centre = (1.0, -2.0, 0.5)
    c2w = _ring(64, centre=centre, dist=5.5)
    path = _write(_dataset(c2w, fov_deg=40.0), tmp_path / "ds")  # no box in the file
    assert load_transforms(path).aabb is None
    _, ds = source_dataset(path, None, None, quiet=True)
    assert ds.aabb_source.startswith("estimated from 64 cameras") and "(no box in transforms.json)" in ds.aabb_source
    mid, half = ds.aabb.mean(0), (ds.aabb[1] - ds.aabb[0]) / 2
    assert torch.allclose(mid, torch.tensor(centre), atol=1e-3)
    dist = (c2w[:, :3, 3] - torch.tensor(centre)).norm(dim=-1)  # 5.49 for every camera
    assert float(dist.min()) > 5.0
    assert torch.allclose(half, dist.median() * math.sin(math.radians(20.0)), atol=1e-3)  # the view's half-width there
    assert not bool(((c2w[:, :3, 3] >= ds.aabb[0]) & (c2w[:, :3, 3] <= ds.aabb[1])).all(-1).any())  # no camera inside


def _write_points3d_bin(path: Path, xyz: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    buf = [struct.pack("<Q", len(xyz))]
    for k, p in enumerate(xyz):
        track = [(1, k), (2, k)]
        buf.append(struct.pack("<Q3d3Bd", k + 1, *p, 10, 20, 30, 0.5) + struct.pack("<Q", len(track))
                   + b"".join(struct.pack("<ii", *t) for t in track))
    path.write_bytes(b"".join(buf))


@pytest.mark.parametrize("fmt", ["bin", "txt", "ply"])
def test_box_estimated_from_sfm_points(fmt, tmp_path):
    # The capture in the dataset's frame; the points in COLMAP's, x_dataset = 2 (x_colmap - c) (photos2dataset's
    # sfm_normalisation), except nerfstudio's ply, which is in the json's frame already.
    c2w = _ring(16, dist=2.0)
    rng = np.random.default_rng(1)
    obj = rng.uniform(-0.2, 0.2, (400, 3)) * np.array([1.0, 0.5, 1.5])  # the object, in the dataset frame
    stray = rng.uniform(-30, 30, (6, 3))  # a few wild triangulations far outside every view
    pts = np.concatenate([obj, stray])
    c = np.array([3.0, -1.0, 0.5])
    folder = tmp_path / "ds"
    if fmt == "ply":
        import trimesh

        folder.mkdir()
        trimesh.PointCloud(pts).export(folder / "sparse_pc.ply")
        path = _write(_dataset(c2w), folder, ply_file_path="sparse_pc.ply")
    else:
        colmap = pts / 2.0 + c
        if fmt == "bin":
            _write_points3d_bin(folder / "sparse" / "points3D.bin", colmap)
        else:
            (folder / "sparse").mkdir(parents=True)
            (folder / "sparse" / "points3D.txt").write_text(
                "# 3D point list\n" + "".join(f"{k + 1} {p[0]} {p[1]} {p[2]} 1 2 3 0.5 1 {k}\n" for k, p in enumerate(colmap)))
        path = _write(_dataset(c2w), folder, sfm_normalisation={"centre": c.tolist(), "scale": 2.0})
    _, ds = source_dataset(path, None, None, quiet=True)
    assert "SfM points" in ds.aabb_source and ({"bin": "points3D.bin", "txt": "points3D.txt", "ply": "sparse_pc.ply"}[fmt]
                                                in ds.aabb_source)
    lo, hi = ds.aabb.double().numpy()
    ext = np.array([0.2, 0.1, 0.3])
    assert (lo < -0.9 * ext).all() and (hi > 0.9 * ext).all()  # holds the object (1st..99th percentiles, padded)
    assert (lo > -ext - 0.1).all() and (hi < ext + 0.1).all()  # and is tight: no stray point, 10 % padding
    cam_only = B.box_from_cameras(c2w, ds.intrinsics)
    assert float((hi - lo).max()) < float((cam_only[1] - cam_only[0]).min())  # tighter than the cameras alone


# --------------------------------------------------------------------------------------------- looking away


def test_cameras_looking_away_from_the_box_are_one_clear_error(tmp_path):
    path = _write(_dataset(_ring(12, dist=4.0, away=True)), tmp_path / "ds", aabb=[[-0.5] * 3, [0.5] * 3])
    with pytest.raises(InputError) as err:
        source_dataset(path, None, None, quiet=True)
    msg = str(err.value)
    assert "none of the 12 cameras looks at the scene box [-0.5..0.5]^3" in msg and "OpenCV" in msg
    assert "\n" not in msg
    # The same capture without a box: the point nearest the optical axes is behind every camera.
    path2 = _write(_dataset(_ring(12, dist=4.0, away=True)), tmp_path / "ds2")
    with pytest.raises(InputError, match="behind every camera"):
        source_dataset(path2, None, None, quiet=True)
    # Facing the box, the same cameras pass.
    ok = _write(_dataset(_ring(12, dist=4.0)), tmp_path / "ok", aabb=[[-0.5] * 3, [0.5] * 3])
    assert source_dataset(ok, None, None, quiet=True)[1].aabb is not None


def test_cli_exit_2_one_line_for_cameras_looking_away(tmp_path, capsys):
    path = _write(_dataset(_ring(12, dist=4.0, away=True)), tmp_path / "ds", aabb=[[-0.5] * 3, [0.5] * 3])
    rc = cli.main(["train", str(path), "--out", str(tmp_path / "run"), "--steps", "1"])
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert rc == 2 and len(err) == 1 and err[0].startswith("codesign: error: ") and "looks at the scene box" in err[0]
    assert not (tmp_path / "run").exists()


# -------------------------------------------------------------------------------------- the capture protocol


def test_downscale_scales_images_and_intrinsics_consistently(tmp_path):
    # A 3D point projects to full-resolution pixel (u, v); a bright 2x2 block there. After --downscale 2 the
    # block is one pixel, and it is where the downscaled intrinsics project the same point.
    W, H = 24, 16
    K = Intrinsics(fx=30.0, fy=28.0, cx=13.0, cy=7.0, width=W, height=H)  # principal point off-centre
    c2w = torch.eye(4)
    u, v = torch.tensor(17.3), torch.tensor(5.6)  # pixel coordinates (pixel centres at +0.5)
    point = torch.stack([(u - K.cx) * 3.0 / K.fx, -(v - K.cy) * 3.0 / K.fy, torch.tensor(-3.0)])  # depth 3, in front
    assert torch.allclose(K.fx * point[0] / 3.0 + K.cx, u)
    img = torch.rand((1, H, W, 3), generator=torch.Generator().manual_seed(0)) * 0.3
    bu, bv = int(u) // 2 * 2, int(v) // 2 * 2
    img[0, bv:bv + 2, bu:bu + 2] = 0.9
    ds = ViewDataset(images=img, intrinsics=[K], c2w=c2w[None], names=["a.png"], aabb=torch.tensor([[-1.0] * 3, [1.0] * 3]))
    path = write_transforms(ds, tmp_path / "ds")
    _, small = source_dataset(path, {"train": {"downscale": 2}}, None, quiet=True)
    Ks = small.intrinsics[0]
    assert (Ks.width, Ks.height) == (12, 8) and tuple(small.images.shape) == (1, 8, 12, 3)
    assert (Ks.fx, Ks.fy, Ks.cx, Ks.cy) == (15.0, 14.0, 6.5, 3.5)
    # Area filter: every output pixel is the mean of its 2x2 block of the full-resolution image as stored.
    full = load_transforms(path).images[0]
    assert torch.allclose(small.images[0], full.reshape(8, 2, 12, 2, 3).mean((1, 3)), atol=1e-6)
    us, vs = Ks.fx * point[0] / 3.0 + Ks.cx, -Ks.fy * point[1] / 3.0 + Ks.cy
    assert torch.allclose(torch.stack([us, vs]), torch.stack([u, v]) / 2, atol=1e-5)  # the same point, half the pixels
    bright = torch.nonzero(small.images[0, ..., 0] > 0.8)
    assert bright.tolist() == [[int(vs), int(us)]]


def test_downscale_on_a_scene_file_says_what_to_set(tmp_path):
    from tests.data_factories import write_scene

    scene = write_scene(tmp_path / "scene")
    with pytest.raises(InputError, match="views.resolution"):
        source_dataset(scene, {"train": {"downscale": 2}}, None, quiet=True)


def test_every_8th_view_of_a_capture_is_held_out(tmp_path):
    path = write_transforms_dataset(tmp_path / "ds", n=17, size=8)
    scene, ds = source_dataset(path, None, None, quiet=True)
    assert scene.cfg.views.heldout_every == 8
    train, test = split_views(ds, scene.cfg.views.heldout_every)
    assert test.names == ["images/000.png", "images/008.png", "images/016.png"] and len(train) == 14
    assert not set(test.names) & set(train.names)
    # The user's hold-out wins.
    scene5, _ = source_dataset(path, {"views": {"heldout_every": 5}}, None, quiet=True)
    assert scene5.cfg.views.heldout_every == 5


def test_camera_path_is_smooth_closed_and_through_the_cameras():
    from codesign.evaluation import camera_path

    c2w = _ring(24, dist=3.0)
    shuffled = c2w[torch.randperm(24, generator=torch.Generator().manual_seed(0))]
    path = camera_path(shuffled, n_frames=32)
    assert path.shape == (32, 4, 4) and torch.allclose(path[0], shuffled[0], atol=1e-5)  # starts at a camera
    R = path[:, :3, :3]
    assert torch.allclose(R.transpose(1, 2) @ R, torch.eye(3).expand(32, 3, 3), atol=1e-5)
    centres = path[:, :3, 3]
    steps = (centres - centres.roll(1, 0)).norm(dim=-1)  # closed: the last frame steps to the first like the rest
    ring_step = 2 * math.pi * 3.0 / 32
    assert float(steps.max()) < 1.6 * ring_step  # no jumps across the ring although the cameras were shuffled
    assert torch.allclose(centres.norm(dim=-1), torch.full((32,), 3.0), atol=0.1)  # stays near the cameras
    # Aimed at a point: every frame looks straight at it (OpenGL: down -z), upright frames stay upright.
    target = torch.tensor([0.2, -0.1, 0.3])
    aimed = camera_path(shuffled, n_frames=32, look_at=target)
    towards = torch.nn.functional.normalize(target - aimed[:, :3, 3], dim=-1)
    assert torch.allclose((-aimed[:, :3, 2] * towards).sum(-1), torch.ones(32), atol=1e-5)
    Ra = aimed[:, :3, :3]
    assert torch.allclose(Ra.transpose(1, 2) @ Ra, torch.eye(3).expand(32, 3, 3), atol=1e-5)
    assert bool(((aimed[:, :3, 1] * path[:, :3, 1]).sum(-1) > 0.9).all())


def test_train_on_a_capture_writes_box_protocol_metrics_and_video(tmp_path, capsys):
    from PIL import Image

    views = sphere_dataset(n_views=9, res=16, dist=2.0)
    far = ViewDataset(images=views.images, intrinsics=views.intrinsics, c2w=views.c2w.clone(), names=views.names,
                      background=views.background)  # a capture: no box, no masks
    far.c2w[:, :3, 3] *= 3.0  # cameras 6 units away: the old [-1, 1]^3 default would miss the object's scale
    path = write_transforms(far, tmp_path / "ds")
    # Few rays and samples: what is checked is the box, the split, the files and their sizes, not the fit.
    rc = cli.main(["train", str(path), "--out", str(tmp_path / "run"), "--steps", "2", "--downscale", "2",
                   "--field", "vanilla", "--set", "train.batch_rays=64", "--set", "train.n_samples=8"])
    err = capsys.readouterr().err
    assert rc == 0, err
    box_lines = [ln for ln in err.splitlines() if "scene box" in ln]
    assert len(box_lines) == 1 and "estimated from 9 cameras" in box_lines[0]
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert m["scene_box"]["source"].startswith("estimated from 9 cameras")
    assert len(m["scene_box"]["min"]) == 3 and m["scene_box"]["max"][0] > 1.0  # the box follows the cameras' scale
    assert m["heldout"]["views"] == 2 and m["heldout"]["every"] == 8 and m["train"]["views"] == 7
    assert m["train"]["resolution"] == [8, 8] and m["dataset"]["downscale"] == 2
    assert {"psnr_full", "ssim"} <= set(m["heldout"])
    gif = tmp_path / "run" / m["video"]
    with Image.open(gif) as im:
        assert im.n_frames == 32 and im.size == (8, 8)
    # codesign evaluate re-scores the same held-out views at the same downscale (the run's config).
    assert cli.main(["evaluate", str(tmp_path / "run"), "--video"]) == 0
    ev = json.loads((tmp_path / "run" / "metrics.json").read_text())["evaluate"]
    assert ev["psnr_full"] == pytest.approx(m["heldout"]["psnr_full"], abs=1e-3)
    assert ev["ssim"] == pytest.approx(m["heldout"]["ssim"], abs=1e-4)
    with Image.open(ev["video"]) as im:
        assert im.n_frames == 32 and im.size == (8, 8)
