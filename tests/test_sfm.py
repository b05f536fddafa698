"""Structure from motion (pycolmap): bad input is refused clearly; a small synthetic capture is reconstructed with
poses that match the true ones, and the written dataset loads as transforms.json and as LLFF."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

pytest.importorskip("pycolmap", reason="pycolmap is not installed (pip install pycolmap==4.2.1)")

from codesign.data.blender import load_transforms  # noqa: E402
from codesign.data.llff import load_llff  # noqa: E402
from codesign.data.procedural import make_can  # noqa: E402
from codesign.data.sfm import build_dataset, grabcut_mask, photos_to_dataset  # noqa: E402
from codesign.errors import InputError  # noqa: E402
from codesign.geometry.align import align_cameras, apply_similarity, pose_errors  # noqa: E402

DISTANCE = 0.3
N_VIEWS = 14
RES = 160
# Median rotation error allowed on the small capture (14 views at 160 px; the 40-view 256 px benchmark
# reaches ~0.05 deg): a wrong axis convention or a transposed rotation gives tens of degrees.
MAX_ROT_DEG = 1.0
# Camera-centre error allowed, as a fraction of the camera distance.
MAX_TRANS_FRAC = 0.03


def _write_png(arr: np.ndarray, path: Path) -> None:
    Image.fromarray(arr).save(path)


def _noise(seed: int, size: int = 64) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (size, size, 3), dtype=np.uint8)


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    """Photos of the procedural can in a textured room + one noise photo; masks; the true views."""
    from codesign.data import synth

    try:
        synth.offscreen_renderer(8, 8)
    except Exception as e:  # noqa: BLE001 - any GL/EGL failure means "cannot render here"
        pytest.skip(f"pyrender cannot create a headless (EGL) OpenGL context: {type(e).__name__}: {e}")
    from codesign.data.sfm import Room, render_textured_room

    gt = render_textured_room(make_can(), count=N_VIEWS, resolution=(RES, RES), distance=DISTANCE,
                              elevation_range=(20.0, 60.0), room=Room(texture_size=384))
    root = tmp_path_factory.mktemp("sfm")
    photos, masks = root / "photos", root / "masks"
    photos.mkdir()
    masks.mkdir()
    for i, name in enumerate(gt.names):
        _write_png((gt.images[i].numpy() * 255).round().astype(np.uint8), photos / name)
        _write_png((gt.masks[i].numpy() * 255).astype(np.uint8), masks / name)
    _write_png(_noise(7, RES), photos / "z_noise.png")  # shares nothing with the room: cannot register
    _write_png(np.zeros((RES, RES), np.uint8), masks / "z_noise.png")
    out = root / "dataset"
    summary = build_dataset(photos, out, camera_model="PINHOLE", mask_dir=masks, verbose=False)
    return gt, photos, masks, out, summary


# ----------------------------------------------------------------------------------------------------------------
# Bad input


def test_empty_folder_is_refused(tmp_path):
    with pytest.raises(InputError, match=r"found 0 photos"):
        photos_to_dataset(tmp_path, tmp_path / "out", verbose=False)


def test_missing_folder_is_refused(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        photos_to_dataset(tmp_path / "nope", tmp_path / "out", verbose=False)


def test_two_photos_are_too_few(tmp_path):
    for i in range(2):
        _write_png(_noise(i), tmp_path / f"{i}.png")
    (tmp_path / "notes.txt").write_text("not a photo")
    with pytest.raises(InputError, match=r"found 2 photos .*1 other files ignored.*at least 3"):
        photos_to_dataset(tmp_path, tmp_path.parent / f"{tmp_path.name}_out", verbose=False)


def test_photos_of_different_sizes_are_refused(tmp_path):
    for i in range(3):
        _write_png(_noise(i, 32 + 8 * (i == 2)), tmp_path / f"{i}.png")
    with pytest.raises(InputError, match=r"2\.png is 40x40 but 0\.png is 32x32"):
        photos_to_dataset(tmp_path, tmp_path.parent / f"{tmp_path.name}_out", verbose=False)


def test_unrelated_noise_photos_say_what_was_found(tmp_path):
    src = tmp_path / "noise"
    src.mkdir()
    for i in range(4):
        _write_png(_noise(i, 96), src / f"{i}.png")
    out = tmp_path / "out"
    with pytest.raises(InputError, match=r"4 photos .*keypoints per photo.*0 verified pairs, 0 registered") as e:
        photos_to_dataset(src, out, verbose=False)
    assert "\n" not in str(e.value)
    assert not out.exists(), "a failed run must not leave a half-written dataset"
    assert [p.name for p in tmp_path.iterdir()] == ["noise"], "the temporary COLMAP folder must be removed"


def test_bad_modes_are_refused(tmp_path):
    with pytest.raises(InputError, match="matcher"):
        photos_to_dataset(tmp_path, tmp_path / "o", matcher="vocab", verbose=False)
    with pytest.raises(InputError, match="camera model"):
        photos_to_dataset(tmp_path, tmp_path / "o", camera_model="FISHEYE", verbose=False)


def test_non_empty_output_needs_force(capture):
    _, photos, _, out, _ = capture
    with pytest.raises(InputError, match=f"output folder {out} is not empty.*force"):
        photos_to_dataset(photos, out, verbose=False)


def test_masks_must_cover_every_photo(capture, tmp_path):
    _, photos, _, _, _ = capture
    partial = tmp_path / "m"
    partial.mkdir()
    _write_png(np.zeros((RES, RES), np.uint8), partial / "r_000.png")
    with pytest.raises(InputError, match=rf"no mask for {N_VIEWS} of {N_VIEWS + 1} photos"):
        photos_to_dataset(photos, tmp_path / "o", mask_dir=partial, verbose=False)


# ----------------------------------------------------------------------------------------------------------------
# A real reconstruction


def _aligned(capture):
    gt, _, _, out, summary = capture
    ds = load_transforms(out)
    index = {n: i for i, n in enumerate(gt.names)}
    idx = [index[Path(n).name] for n in ds.names]
    true = gt.c2w[idx].double()
    aligned, sim = align_cameras(ds.c2w.double(), true)
    return ds, idx, true, aligned, sim


def test_registers_the_capture_and_lists_the_rest(capture):
    gt, _, _, out, summary = capture
    real = [n for n in summary.registered if n != "z_noise.png"]
    assert len(real) >= 0.9 * N_VIEWS
    assert "z_noise.png" in summary.unregistered
    assert sorted(summary.registered + summary.unregistered) == sorted(gt.names + ["z_noise.png"])
    listed = (out / "unregistered.txt").read_text().split()
    assert listed == summary.unregistered
    assert sorted(p.name for p in (out / "images").iterdir()) == summary.registered
    saved = json.loads((out / "sfm_summary.json").read_text())
    assert saved["unregistered"] == summary.unregistered and saved["n_images"] == N_VIEWS + 1
    assert not any(p.name.startswith(".") for p in out.parent.iterdir()), "temporary folders left behind"


def test_recovered_poses_match_the_true_ones(capture):
    gt, _, _, _, summary = capture
    ds, idx, true, aligned, _ = _aligned(capture)
    rot, trans = pose_errors(aligned, true)
    assert float(rot.median()) < MAX_ROT_DEG, rot
    assert float((trans / DISTANCE).median()) < MAX_TRANS_FRAC, trans
    K, Kt = ds.intrinsics[0], gt.intrinsics[0]
    assert K.width == RES and K.height == RES
    assert abs(K.fx - Kt.fx) / Kt.fx < 0.02 and abs(K.fy - Kt.fy) / Kt.fy < 0.02
    assert summary.camera["camera_model"] == "PINHOLE" and not K.has_distortion


def test_world_frame_is_centred_on_the_object_with_unit_camera_distance(capture):
    gt, _, _, _, _ = capture
    ds, _, true, aligned, (s, R, t) = _aligned(capture)
    # The dataset's origin (the focus point of the optical axes) maps onto the true look-at point.
    centre_true = torch.as_tensor(np.asarray(gt.aabb, dtype=np.float64)).mean(0)
    origin = apply_similarity(torch.zeros(1, 3, dtype=torch.float64), s, R, t)[0]
    assert float(torch.linalg.norm(origin - centre_true)) < 0.03 * DISTANCE
    assert float(torch.linalg.norm(ds.c2w[:, :3, 3], dim=-1).median()) == pytest.approx(1.0, abs=1e-4)
    # The aabb (from the points inside the masks) holds the true object centre.
    lo, hi = ds.aabb.double()
    c = (R.T @ (centre_true - t)) / s
    assert bool(((c > lo) & (c < hi)).all()), (c, ds.aabb)


def test_dataset_loads_with_masks_and_as_llff(capture):
    gt, _, masks_dir, out, summary = capture
    ds = load_transforms(out / "transforms.json")
    assert len(ds) == len(summary.registered) and ds.masks is not None
    for k, n in enumerate(ds.names):
        want = np.asarray(Image.open(masks_dir / Path(n).name)) > 127
        assert np.array_equal(ds.masks[k].numpy() > 0.5, want)
    ll = load_llff(out, factor=1, split="all", recenter=False, bd_factor=None)
    assert len(ll) == len(ds)
    assert torch.allclose(ll.c2w, ds.c2w, atol=1e-5)
    assert [Path(n).name for n in ds.names] == ll.names
    assert ll.intrinsics[0].fx == pytest.approx(ds.intrinsics[0].fx, rel=1e-6)
    nf = ll.near_far
    assert bool((nf[:, 0] > 0).all() and (nf[:, 0] < nf[:, 1]).all())
    # Every camera is ~1 from the object centre: near bounds lie well inside, far bounds reach the room walls.
    assert float(nf[:, 0].max()) < 1.0 < float(nf[:, 1].min())


def test_keypoint_depths_put_the_models_points_on_their_pixels_rays(capture):
    """The keypoints photos2dataset's model gives each view (read by hand, as pycolmap reads them): at its
    depth along its pixel's ray lies the model's point (pycolmap's, mapped to the dataset's frame), within
    about a pixel."""
    import pycolmap

    from codesign.data.colmap_model import read_observations
    from codesign.geometry.camera import pixel_rays

    _, _, _, out, _ = capture
    rec = pycolmap.Reconstruction(str(out / "sparse"))
    obs = read_observations(out / "sparse" / "images.bin")
    meta = json.loads((out / "transforms.json").read_text())
    c, scale = np.asarray(meta["sfm_normalisation"]["centre"]), meta["sfm_normalisation"]["scale"]
    ds = load_transforms(out / "transforms.json")
    kp = ds.sfm_depth.numpy()
    n = 0
    for im in rec.images.values():
        xy = np.array([p.xy for p in im.points2D if p.has_point3D()])
        assert np.allclose(obs[im.name][0], xy)
        view = [Path(nm).name for nm in ds.names].index(im.name)
        X = np.array([rec.points3D[p.point3D_id].xyz for p in im.points2D if p.has_point3D()])
        err = np.array([rec.points3D[p.point3D_id].error for p in im.points2D if p.has_point3D()])
        X = scale * (X[err <= 2.0] - c)
        rows = kp[kp[:, 0] == view]
        assert len(rows) == len(X) > 0
        o, d = pixel_rays(ds.intrinsics[view], ds.c2w[view], torch.from_numpy(rows[:, 1:3] + 0.5).float())
        at = (o + torch.from_numpy(rows[:, 3:4]) * d).double().numpy()
        off_px = np.linalg.norm(at - X, axis=1) / rows[:, 3] * ds.intrinsics[view].fx
        assert np.median(off_px) < 1.0 and np.percentile(off_px, 95) < 2.5
        n += len(rows)
    assert n == len(kp)


def test_grabcut_mask_recovers_a_disc():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 60, (96, 96, 3), dtype=np.uint8)
    yy, xx = np.mgrid[:96, :96]
    disc = (xx - 48) ** 2 + (yy - 44) ** 2 < 20**2
    img[disc] = (220, 40, 40) + rng.integers(0, 20, (int(disc.sum()), 3))
    ang = rng.uniform(0, 2 * np.pi, 40)
    rad = 18 * np.sqrt(rng.uniform(0, 1, 40))
    pts = np.stack([48 + rad * np.cos(ang), 44 + rad * np.sin(ang)], 1)
    m = grabcut_mask(img, pts)
    iou = (m & disc).sum() / (m | disc).sum()
    assert iou > 0.9
    assert not grabcut_mask(img, pts[:2]).any()


def test_cli_reports_bad_input_in_one_line(tmp_path, capsys):
    from codesign.cli import main

    code = main(["photos2dataset", str(tmp_path), "--out", str(tmp_path / "out")])
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("codesign: error: found 0 photos in")
