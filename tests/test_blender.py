"""Blender / nerfstudio transforms.json: round trip, format variants, and one clear error per kind of bad data."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from scipy.spatial.transform import Rotation

from codesign.data.blender import load_transforms, write_transforms
from codesign.data.types import ViewDataset
from codesign.geometry.camera import Intrinsics

H, W = 6, 8


def _poses(n: int) -> torch.Tensor:
    c2w = torch.eye(4).repeat(n, 1, 1)
    c2w[:, :3, :3] = torch.from_numpy(Rotation.random(n, random_state=0).as_matrix()).float()
    c2w[:, :3, 3] = torch.randn(n, 3, generator=torch.Generator().manual_seed(n))
    return c2w


def _dataset(n: int = 3, shared: bool = True) -> ViewDataset:
    g = torch.Generator().manual_seed(0)
    images = torch.randint(0, 256, (n, H, W, 3), generator=g).float() / 255.0  # already 8-bit quantised
    masks = torch.randint(0, 256, (n, H, W), generator=g).float() / 255.0
    depths = torch.rand(n, H, W, generator=g) * 3.0
    depths[:, 0, 0] = 0.0
    K = Intrinsics(fx=7.5, fy=7.25, cx=4.1, cy=2.9, width=W, height=H, distortion=(-0.1, 0.02, 0.001, 1e-3, -2e-4))
    Ks = [K if shared else Intrinsics(fx=7.0 + i, fy=7.0 + i, cx=4.0, cy=3.0, width=W, height=H) for i in range(n)]
    return ViewDataset(
        images=images, intrinsics=Ks, c2w=_poses(n), masks=masks, depths=depths,
        names=[f"view_{i}.png" for i in range(n)], aabb=torch.tensor([[-1.0, -2.0, -0.5], [1.0, 2.0, 0.5]]),
        background=(0.25, 0.5, 1.0),
    )


@pytest.mark.parametrize("shared", [True, False], ids=["global-intrinsics", "per-frame-intrinsics"])
def test_round_trip_exact(tmp_path, shared):
    ds = _dataset(shared=shared)
    path = write_transforms(ds, tmp_path / "out")
    assert path == tmp_path / "out" / "transforms.json"
    meta = json.loads(path.read_text())
    assert ("fl_x" in meta) == shared and ("fl_x" in meta["frames"][0]) != shared
    back = load_transforms(path)
    assert torch.equal(back.images, ds.images)  # bit-identical
    assert torch.equal(back.masks, ds.masks)
    assert torch.equal(back.depths, ds.depths)
    torch.testing.assert_close(back.c2w, ds.c2w, atol=1e-6, rtol=0)
    for a, b in zip(back.intrinsics, ds.intrinsics):
        assert (a.width, a.height) == (b.width, b.height)
        np.testing.assert_allclose([a.fx, a.fy, a.cx, a.cy, *a.distortion], [b.fx, b.fy, b.cx, b.cy, *b.distortion], atol=1e-6)
    assert torch.equal(back.aabb, ds.aabb) and back.background == ds.background
    assert back.names == [f"images/view_{i}.png" for i in range(3)]
    # the folder form of the path finds transforms.json; no temporary files are left behind
    assert torch.equal(load_transforms(tmp_path / "out").images, ds.images)
    assert not [p for p in (tmp_path / "out").rglob("*") if p.name.endswith(".tmp")]


def test_float_images_are_rounded_to_8_bits(tmp_path):
    ds = _dataset(1)
    ds.images = torch.full((1, H, W, 3), 0.5)  # 127.5 -> rounds to 128
    back = load_transforms(write_transforms(ds, tmp_path))
    assert torch.equal(back.images, torch.full((1, H, W, 3), 128 / 255.0))


def _write_png(path: Path, arr: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(arr).save(path)


def _blender_scene(root: Path, n: int = 2, rgba: bool = True, **extra) -> Path:
    """Blender's NeRF export: camera_angle_x, file paths without extension, RGBA images."""
    frames = []
    for i in range(n):
        rgba_img = np.zeros((H, W, 4), np.uint8)
        rgba_img[..., 0] = 200
        rgba_img[..., 3] = 0
        rgba_img[2:4, 2:6, 3] = 255
        rgba_img[4, 4, 3] = 51
        _write_png(root / "train" / f"r_{i}.png", rgba_img if rgba else rgba_img[..., :3].copy())
        frames.append({"file_path": f"./train/r_{i}", "rotation": 0.1, "transform_matrix": _poses(n)[i].double().tolist()})
    meta = {"camera_angle_x": 0.6911112070083618, "frames": frames, **extra}
    path = root / "transforms_train.json"
    path.write_text(json.dumps(meta))
    return path


def test_blender_rgba_composited_and_alpha_mask(tmp_path):
    _blender_scene(tmp_path, background=[0.0, 1.0, 0.0])
    ds = load_transforms(tmp_path, split="train")
    K = ds.intrinsics[0]
    assert K.fx == pytest.approx(0.5 * W / math.tan(0.5 * 0.6911112070083618)) and K.fy == K.fx
    assert (K.cx, K.cy, K.width, K.height) == (W / 2, H / 2, W, H)
    assert ds.masks is not None and ds.masks[0, 2, 2].item() == 1.0 and ds.masks[0, 0, 0].item() == 0.0
    assert ds.masks[0, 4, 4].item() == pytest.approx(0.2)
    # opaque pixel keeps its colour, transparent pixel shows the background, partial alpha blends
    torch.testing.assert_close(ds.images[0, 2, 2], torch.tensor([200 / 255, 0.0, 0.0]))
    torch.testing.assert_close(ds.images[0, 0, 0], torch.tensor([0.0, 1.0, 0.0]))
    torch.testing.assert_close(ds.images[0, 4, 4], torch.tensor([0.2 * 200 / 255, 0.8, 0.0]))
    torch.testing.assert_close(ds.c2w, _poses(2))
    assert ds.background == (0.0, 1.0, 0.0) and ds.names == ["./train/r_0", "./train/r_1"]
    # the caller's background wins; without either, white (NeRF's Blender setting)
    assert load_transforms(tmp_path / "transforms_train.json", background=(0.0, 0.0, 0.0)).images[0, 0, 0].sum() == 0


def test_rgb_without_alpha_has_no_mask(tmp_path):
    _blender_scene(tmp_path, rgba=False)
    ds = load_transforms(tmp_path / "transforms_train.json")
    assert ds.masks is None and ds.depths is None and ds.aabb is None


def test_distortion_keys_and_per_frame_override(tmp_path):
    _write_png(tmp_path / "a.png", np.zeros((H, W, 3), np.uint8))
    _write_png(tmp_path / "b.jpg", np.zeros((H, W, 3), np.uint8))
    meta = {
        "fl_x": 9.0, "fl_y": 8.0, "cx": 4.5, "cy": 3.5, "w": W, "h": H, "camera_model": "OPENCV",
        "k1": -0.1, "k2": 0.02, "k3": 0.003, "p1": 0.004, "p2": 0.005,
        "frames": [
            {"file_path": "a.png", "transform_matrix": np.eye(4).tolist()},
            {"file_path": "b", "transform_matrix": np.eye(4).tolist(), "fl_x": 11.0, "k1": 0.0},
        ],
    }
    (tmp_path / "transforms.json").write_text(json.dumps(meta))
    ds = load_transforms(tmp_path)
    assert ds.intrinsics[0].distortion == (-0.1, 0.02, 0.003, 0.004, 0.005)  # (k1, k2, k3, p1, p2)
    assert ds.intrinsics[1].fx == 11.0 and ds.intrinsics[1].fy == 8.0 and ds.intrinsics[1].distortion[0] == 0.0


def test_split_by_filenames(tmp_path):
    ds = _dataset(3)
    path = write_transforms(ds, tmp_path)
    meta = json.loads(path.read_text())
    meta["train_filenames"] = ["images/view_0.png", "./images/view_2.png"]
    path.write_text(json.dumps(meta))
    train = load_transforms(path, split="train")
    assert train.names == ["images/view_0.png", "images/view_2.png"]
    torch.testing.assert_close(train.c2w, ds.c2w[[0, 2]])
    with pytest.raises(ValueError, match="test_filenames"):
        load_transforms(path, split="test")


def test_downscale(tmp_path):
    ds = _dataset(2)
    ds.depths[:] = 2.0
    ds.depths[:, :2, :2] = 0.0
    ds.depths[:, 0, 0] = 0.0
    ds.depths[:, 1, 1] = 4.0  # block (0, 0) holds one valid depth 4.0 among zeros
    path = write_transforms(ds, tmp_path)
    small = load_transforms(path, downscale=2)
    assert small.images.shape == (2, H // 2, W // 2, 3)
    torch.testing.assert_close(small.images, ds.images.reshape(2, H // 2, 2, W // 2, 2, 3).mean((2, 4)))
    torch.testing.assert_close(small.masks, ds.masks.reshape(2, H // 2, 2, W // 2, 2).mean((2, 4)))
    assert small.depths[0, 0, 0].item() == 4.0 and small.depths[0, 1, 1].item() == 2.0
    K, Ks = ds.intrinsics[0], small.intrinsics[0]
    assert (Ks.fx, Ks.cx, Ks.width) == (K.fx / 2, K.cx / 2, W // 2)
    # nerfstudio's pre-downscaled images_2/ copies are used when present
    marker = np.full((H // 2, W // 2, 3), 7, np.uint8)
    for i in range(2):
        _write_png(tmp_path / "images_2" / f"view_{i}.png", marker)
    pre = load_transforms(path, downscale=2)
    assert torch.equal(pre.images, torch.full((2, H // 2, W // 2, 3), 7 / 255.0))
    with pytest.raises(ValueError, match="downscale"):
        load_transforms(path, downscale=0)


def test_depth_png_millimetres_and_scale_factor(tmp_path):
    _write_png(tmp_path / "a.png", np.zeros((H, W, 3), np.uint8))
    mm = np.full((H, W), 1500, np.uint16)
    mm[0, 0] = 0
    Image.fromarray(mm).save(tmp_path / "d.png")
    frame = {"file_path": "a.png", "depth_file_path": "d.png", "transform_matrix": np.eye(4).tolist()}
    meta = {"fl_x": 5.0, "frames": [frame]}
    (tmp_path / "transforms.json").write_text(json.dumps(meta))
    d = load_transforms(tmp_path).depths[0]
    assert d[1, 1].item() == pytest.approx(1.5) and d[0, 0].item() == 0.0  # millimetres -> metres
    meta["depth_unit_scale_factor"] = 1e-4
    (tmp_path / "transforms.json").write_text(json.dumps(meta))
    assert load_transforms(tmp_path).depths[0, 1, 1].item() == pytest.approx(0.15)


# ---------------------------------------------------------------------------------------------------- bad data


def _valid(root: Path) -> dict:
    for i in range(2):
        _write_png(root / "images" / f"{i}.png", np.zeros((H, W, 3), np.uint8))
    return {
        "fl_x": 5.0, "fl_y": 5.0, "cx": 4.0, "cy": 3.0, "w": W, "h": H,
        "frames": [{"file_path": f"images/{i}.png", "transform_matrix": np.eye(4).tolist()} for i in range(2)],
    }


def _mutate_pose(value):
    def f(meta, root):
        meta["frames"][1]["transform_matrix"] = value
    return f


def _del(*keys):
    def f(meta, root):
        for k in keys:
            meta.pop(k)
    return f


def _other_size(meta, root):
    _write_png(root / "images" / "1.png", np.zeros((H + 2, W, 3), np.uint8))
    for k in ("w", "h"):
        meta.pop(k)


def _not_rigid():
    T = np.eye(4)
    T[:3, :3] *= 2.0
    return T.tolist()


def _zero_fov(meta, root):
    meta.pop("fl_x")
    meta.pop("fl_y")
    meta["camera_angle_x"] = 0.0


def _nan_pose():
    T = np.eye(4)
    T[0, 3] = float("nan")
    return T.tolist()


BAD = {
    "missing-frames": (_del("frames"), ValueError, "missing key 'frames'"),
    "empty-frames": (lambda m, r: m.update(frames=[]), ValueError, "non-empty"),
    "missing-transform": (lambda m, r: m["frames"][0].pop("transform_matrix"), ValueError, "transform_matrix"),
    "missing-file-path": (lambda m, r: m["frames"][0].pop("file_path"), ValueError, "file_path"),
    "missing-intrinsics": (_del("fl_x", "fl_y"), ValueError, "no intrinsics"),
    "missing-image": (lambda m, r: (r / "images" / "1.png").unlink(), FileNotFoundError, r"1\.png"),
    "inconsistent-sizes": (_other_size, ValueError, "inconsistent image sizes"),
    "wh-mismatch": (lambda m, r: m.update(w=W + 1), ValueError, "w = 9, h = 6"),
    "non-finite-pose": (_mutate_pose(_nan_pose()), ValueError, "NaN"),
    "non-rigid-pose": (_mutate_pose(_not_rigid()), ValueError, "not a rigid"),
    "reflection-pose": (_mutate_pose(np.diag([1.0, 1.0, -1.0, 1.0]).tolist()), ValueError, "not a rigid"),
    "wrong-shape": (_mutate_pose(np.eye(3).tolist()), ValueError, r"4x4, got shape \(3, 3\)"),
    "bad-last-row": (_mutate_pose([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1]]), ValueError, "last row"),
    "ragged-matrix": (_mutate_pose([[1, 0], [0, 1, 0]]), ValueError, "transform_matrix"),
    "bad-fov": (_zero_fov, ValueError, "camera_angle_x"),
    "fisheye": (lambda m, r: m.update(camera_model="OPENCV_FISHEYE"), ValueError, "OPENCV_FISHEYE"),
    "ngp-fisheye": (lambda m, r: m.update(is_fisheye=True), ValueError, "is_fisheye"),
    "bad-aabb": (lambda m, r: m.update(aabb=[[1, 1, 1], [0, 0, 0]]), ValueError, "aabb"),
    "missing-mask": (lambda m, r: m["frames"][0].update(mask_path="masks/0.png"), FileNotFoundError, "mask file"),
    "missing-depth": (lambda m, r: m["frames"][0].update(depth_file_path="d.npy"), FileNotFoundError, "depth file"),
}


@pytest.mark.parametrize("case", list(BAD), ids=list(BAD))
def test_bad_data_raises_one_clear_error(tmp_path, case):
    mutate, exc, match = BAD[case]
    meta = _valid(tmp_path)
    mutate(meta, tmp_path)
    (tmp_path / "transforms.json").write_text(json.dumps(meta))
    with pytest.raises(exc, match=match) as info:
        load_transforms(tmp_path / "transforms.json")
    assert "transforms.json" in str(info.value) or "1.png" in str(info.value)


def test_missing_and_invalid_json(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.json"):
        load_transforms(tmp_path / "nope.json")
    with pytest.raises(FileNotFoundError, match="transforms.json"):
        load_transforms(tmp_path)
    (tmp_path / "transforms.json").write_text("{ not json")
    with pytest.raises(ValueError, match=r"transforms\.json: invalid JSON"):
        load_transforms(tmp_path)
    (tmp_path / "transforms.json").write_text("[1, 2]")
    with pytest.raises(ValueError, match="JSON object"):
        load_transforms(tmp_path)
    (tmp_path / "transforms.json").write_text(json.dumps({"fl_x": 1.0, "frames": [{"file_path": "x.png"}]}))
    with pytest.raises(ValueError, match="frame 0"):
        load_transforms(tmp_path)


def test_write_rejects_non_finite(tmp_path):
    ds = _dataset(1)
    ds.images[0, 0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="image 0"):
        write_transforms(ds, tmp_path)
    assert not (tmp_path / "transforms.json").exists()
