"""LLFF poses_bounds.npy: axis conversion, write -> load round trip, NeRF's normalisation and hold-out split."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from scipy.spatial.transform import Rotation

from codesign.data.llff import c2w_to_llff, llff_split, llff_to_c2w, load_llff, recenter_poses, write_poses_bounds
from codesign.geometry.align import umeyama
from tests._unchecked import unchecked

N, H, W, FOCAL = 10, 8, 12, 20.0


def _forward_facing(n: int = N) -> torch.Tensor:
    """Cameras on a small grid, looking roughly down -z with small random tilts (a typical LLFF capture)."""
    rots = Rotation.from_rotvec(np.random.default_rng(0).normal(scale=0.1, size=(n, 3))).as_matrix()
    c2w = torch.eye(4, dtype=torch.float64).repeat(n, 1, 1)
    c2w[:, :3, :3] = torch.from_numpy(rots)
    c2w[:, :3, 3] = torch.from_numpy(np.stack([np.arange(n) % 4 * 0.3, np.arange(n) // 4 * 0.2, np.full(n, 5.0)], 1))
    return c2w


def _scene(root: Path, folder: str = "images", size: tuple[int, int] = (H, W), n: int = N) -> tuple[torch.Tensor, np.ndarray]:
    rng = np.random.default_rng(1)
    imgs = rng.integers(0, 256, size=(n, *size, 3), dtype=np.uint8)
    (root / folder).mkdir(parents=True, exist_ok=True)
    for i in range(n):
        Image.fromarray(imgs[i]).save(root / folder / f"IMG_{i:04d}.png")
    c2w = _forward_facing(n)
    near_far = torch.stack([torch.linspace(2.0, 3.0, n), torch.linspace(8.0, 9.0, n)], 1).double()
    write_poses_bounds(c2w, [H, W, FOCAL], near_far, root / "poses_bounds.npy")
    return c2w, imgs


def test_axis_conversion_is_nerfs():
    """LLFF columns (down, right, back): NeRF builds [right, -down, back]; c2w_to_llff inverts it exactly."""
    blocks = np.zeros((1, 3, 5))
    down, right, back = np.array([0.0, -1, 0]), np.array([1.0, 0, 0]), np.array([0.0, 0, 1])
    blocks[0, :, 0], blocks[0, :, 1], blocks[0, :, 2], blocks[0, :, 3] = down, right, back, [1.0, 2.0, 3.0]
    c2w = llff_to_c2w(blocks)
    np.testing.assert_array_equal(c2w[0], [[1, 0, 0, 1], [0, 1, 0, 2], [0, 0, 1, 3], [0, 0, 0, 1]])
    poses = _forward_facing().numpy()
    np.testing.assert_array_equal(llff_to_c2w(c2w_to_llff(poses)), poses)


def test_round_trip_exact(tmp_path):
    c2w, imgs = _scene(tmp_path)
    ds = load_llff(tmp_path, factor=1, split="all", recenter=False, bd_factor=None)
    assert ds.ndc and len(ds) == N and ds.names[0] == "IMG_0000.png"
    assert torch.equal(ds.images, torch.from_numpy(imgs).float() / 255.0)
    torch.testing.assert_close(ds.c2w, c2w.float(), atol=1e-6, rtol=0)
    torch.testing.assert_close(ds.near_far, torch.stack([torch.linspace(2.0, 3.0, N), torch.linspace(8.0, 9.0, N)], 1))
    K = ds.intrinsics[0]
    assert (K.fx, K.fy, K.cx, K.cy, K.width, K.height) == (FOCAL, FOCAL, W / 2, H / 2, W, H)
    raw = np.load(tmp_path / "poses_bounds.npy")
    assert raw.shape == (N, 17)
    np.testing.assert_array_equal(raw[:, [4, 9, 14]], np.tile([H, W, FOCAL], (N, 1)))  # hwf column


def test_factor_uses_images_folder_or_resizes(tmp_path):
    _, imgs = _scene(tmp_path)  # only full-resolution images/
    ds = load_llff(tmp_path, factor=2, split="all", recenter=False, bd_factor=None)
    ref = torch.from_numpy(imgs).float().div(255.0).reshape(N, H // 2, 2, W // 2, 2, 3).mean((2, 4))
    torch.testing.assert_close(ds.images, ref)
    K = ds.intrinsics[0]
    assert (K.fx, K.width, K.height, K.cx) == (FOCAL / 2, W // 2, H // 2, W / 4)  # NeRF's focal / factor
    # with an images_2/ folder its files are used as they are
    small = np.full((H // 2, W // 2, 3), 9, np.uint8)
    (tmp_path / "images_2").mkdir()
    for i in range(N):
        Image.fromarray(small).save(tmp_path / "images_2" / f"IMG_{i:04d}.png")
    assert torch.equal(load_llff(tmp_path, factor=2, split="all").images, torch.full((N, H // 2, W // 2, 3), 9 / 255.0))


def test_holdout_split(tmp_path):
    _scene(tmp_path, n=17)
    train, test = llff_split(17, 8)
    assert test == [0, 8, 16] and train == [i for i in range(17) if i not in (0, 8, 16)]
    ds_test = load_llff(tmp_path, factor=1, split="test")
    ds_train = load_llff(tmp_path, factor=1, split="train")
    ds_all = load_llff(tmp_path, factor=1, split="all")
    assert ds_test.names == ["IMG_0000.png", "IMG_0008.png", "IMG_0016.png"]
    assert len(ds_train) == 14 and "IMG_0008.png" not in ds_train.names
    torch.testing.assert_close(ds_test.c2w, ds_all.c2w[[0, 8, 16]])
    assert llff_split(5, 0) == ([0, 1, 2, 3, 4], [])
    with pytest.raises(ValueError, match="empty"):
        load_llff(tmp_path, factor=1, llffhold=0, split="test")
    with unchecked(), pytest.raises(ValueError, match="split must be"):
        load_llff(tmp_path, factor=1, split="val")


def test_nerf_normalisation(tmp_path):
    """Default bd_factor=0.75 + recentring: smallest near = 1/0.75, average pose = identity, a similarity of the raw poses."""
    c2w, _ = _scene(tmp_path)
    ds = load_llff(tmp_path, factor=1, split="all")
    assert ds.near_far.min().item() == pytest.approx(1 / 0.75)
    poses = ds.c2w.double().numpy()
    _, avg = recenter_poses(poses)
    np.testing.assert_allclose(avg, np.eye(4), atol=1e-6)
    s, R, t = umeyama(c2w[:, :3, 3], ds.c2w[:, :3, 3].double())
    assert s.item() == pytest.approx(1 / (2.0 * 0.75), rel=1e-5)
    torch.testing.assert_close(R @ c2w[:, :3, :3], ds.c2w[:, :3, :3].double(), atol=1e-5, rtol=0)
    # all cameras still look down -z (forward-facing), as NDC needs
    assert (ds.c2w[:, 2, 2] > 0.9).all()


def test_bad_inputs(tmp_path):
    with pytest.raises(FileNotFoundError, match="poses_bounds.npy"):
        load_llff(tmp_path)
    np.save(tmp_path / "poses_bounds.npy", np.zeros((3, 15)))
    with pytest.raises(ValueError, match=r"\(N, 17\)"):
        load_llff(tmp_path)
    _scene(tmp_path)
    with pytest.raises(FileNotFoundError, match="images_4"):
        load_llff(_empty_copy(tmp_path), factor=4)
    (tmp_path / "images" / "IMG_0003.png").unlink()
    with pytest.raises(ValueError, match="9 images but"):
        load_llff(tmp_path, factor=1)
    bad = np.load(tmp_path / "poses_bounds.npy")
    bad[2, 0] = np.nan
    np.save(tmp_path / "poses_bounds.npy", bad)
    with pytest.raises(ValueError, match="NaN"):
        load_llff(tmp_path, factor=1)
    with pytest.raises(ValueError, match="near_far"):
        write_poses_bounds(torch.eye(4).repeat(2, 1, 1), [H, W, FOCAL], torch.ones(3, 2), tmp_path / "x.npy")


def _empty_copy(root: Path) -> Path:
    """A capture folder with poses_bounds.npy but no image folder."""
    out = root / "no_images"
    out.mkdir()
    (out / "poses_bounds.npy").write_bytes((root / "poses_bounds.npy").read_bytes())
    return out
