"""Scene frames: backgrounds, posed composites (object inside, held-out unseen), frames.json round trip and errors."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from PIL import Image

from codesign.data.backgrounds import SKIMAGE_BACKGROUNDS, load_background
from codesign.data.procedural import make_can
from codesign.data.types import Frame, FrameSet
from codesign.geometry.camera import Intrinsics, project_points


@pytest.fixture(scope="module")
def frames_mod():
    """The frames module, or a skip when no headless GL context can be made here."""
    from codesign.data import frames as module
    from codesign.data import synth

    try:
        synth.offscreen_renderer(8, 8)
    except Exception as e:  # noqa: BLE001 - any GL/EGL failure means "cannot render here"
        pytest.skip(f"pyrender cannot create a headless (EGL) OpenGL context: {type(e).__name__}: {e}")
    return module


@pytest.fixture(scope="module")
def small_set(frames_mod):
    can = make_can(segments=24, texture_size=64)
    fs = frames_mod.make_frames(
        can,
        train_backgrounds=["skimage:coffee", "skimage:chelsea"],
        heldout_backgrounds=["skimage:rocket"],
        per_background=3,
        cameras=frames_mod.FrameCameras(resolution=(64, 56), fov_deg=50.0, distance=(0.3, 0.5), max_tilt_deg=30.0),
        seed=5,
    )
    return can, fs


# ------------------------------------------------------------------------------------------------ backgrounds


def test_every_listed_skimage_background_loads_offline_as_rgb():
    for name in SKIMAGE_BACKGROUNDS:
        bg = load_background(f"skimage:{name}", size=(20, 12))
        assert bg.shape == (12, 20, 3) and bg.dtype == torch.float32, name
        assert 0.0 <= bg.min() and bg.max() <= 1.0
        torch.testing.assert_close(torch.round(bg * 255) / 255, bg)  # 8-bit levels: PNG round trips exactly


def test_background_is_centre_cropped_to_aspect(tmp_path):
    # A 30x10 photo: left third red, middle green, right blue. A square crop keeps only the green middle.
    a = np.zeros((10, 30, 3), np.uint8)
    a[:, :10, 0], a[:, 10:20, 1], a[:, 20:, 2] = 255, 255, 255
    Image.fromarray(a).save(tmp_path / "bands.png")
    sq = load_background("bands.png", size=(5, 5), base_dir=tmp_path)
    torch.testing.assert_close(sq, torch.tensor([0.0, 1.0, 0.0]).expand(5, 5, 3), atol=0.02, rtol=0)
    wide = load_background(str(tmp_path / "bands.png"), size=(30, 10))
    torch.testing.assert_close(wide, torch.from_numpy(a.astype(np.float32) / 255))
    grey = load_background("skimage:coins", size=(8, 8))
    torch.testing.assert_close(grey[..., 0], grey[..., 2])


def test_bad_background_specs_raise(tmp_path):
    with pytest.raises(ValueError, match="unknown background 'skimage:lena'"):
        load_background("skimage:lena")
    with pytest.raises(FileNotFoundError, match="missing.png"):
        load_background("missing.png", base_dir=tmp_path)
    (tmp_path / "junk.png").write_bytes(b"not an image")
    with pytest.raises(ValueError, match="junk.png is not a readable image"):
        load_background("junk.png", base_dir=tmp_path)
    with pytest.raises(ValueError, match="must be positive"):
        load_background("skimage:coffee", size=(0, 4))


# ------------------------------------------------------------------------------------------------ make_frames


def test_frames_have_the_object_fully_inside_and_composited(small_set):
    can, fs = small_set
    assert len(fs.train) == 6 and len(fs.heldout) == 3
    lo, hi = np.asarray(can.bounds)
    corners = torch.tensor([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    for fr in fs.train + fs.heldout:
        H, W = fr.K.height, fr.K.width
        assert (H, W) == (56, 64) and fr.mask.shape == (H, W) and fr.background.shape == (H, W, 3)
        m = fr.mask
        assert m.sum() > 30, fr.name
        assert m[0].sum() == 0 and m[-1].sum() == 0 and m[:, 0].sum() == 0 and m[:, -1].sum() == 0, fr.name
        # The mask lies inside the projection of the object's box under obj2cam.
        uv, z = project_points(fr.K, fr.obj2cam.double(), corners.double())
        assert torch.all(z > 0)
        ys, xs = torch.nonzero(m, as_tuple=True)
        assert xs.min() + 0.5 >= uv[:, 0].min() - 0.5 and xs.max() + 0.5 <= uv[:, 0].max() + 0.5
        assert ys.min() + 0.5 >= uv[:, 1].min() - 0.5 and ys.max() + 0.5 <= uv[:, 1].max() + 0.5
        # Outside the mask the image is the photo; inside it is the object, not the photo.
        out = m == 0
        assert torch.equal(fr.image[out], fr.background[out])
        assert (fr.image[~out] - fr.background[~out]).abs().mean() > 0.05
        # Upright-ish: the object's axis points up the image (camera +y) within tilt + roll.
        assert fr.obj2cam[1, 2] > math.cos(math.radians(30.0 + 10.0)) - 1e-6


def test_heldout_frames_use_unseen_backgrounds_and_other_poses(small_set):
    _, fs = small_set
    for h in fs.heldout:
        assert all(not torch.equal(h.background, t.background) for t in fs.train)
    train_poses = torch.stack([f.obj2cam for f in fs.train])
    for h in fs.heldout:
        assert (train_poses - h.obj2cam).abs().amax(dim=(1, 2)).min() > 1e-3
    assert len({f.name for f in fs.train + fs.heldout}) == 9


def test_frames_are_seeded(frames_mod):
    can = make_can(segments=12, texture_size=48)
    kw = dict(train_backgrounds=["skimage:coffee"], heldout_backgrounds=[], per_background=2,
              cameras=frames_mod.FrameCameras(resolution=(32, 32)))
    a = frames_mod.make_frames(can, seed=1, **kw)
    b = frames_mod.make_frames(can, seed=1, **kw)
    c = frames_mod.make_frames(can, seed=2, **kw)
    assert all(torch.equal(x.obj2cam, y.obj2cam) and torch.equal(x.image, y.image) for x, y in zip(a.train, b.train))
    assert not torch.equal(a.train[0].obj2cam, c.train[0].obj2cam)


def test_make_frames_rejects_bad_settings(frames_mod):
    can = make_can(segments=12, texture_size=48)
    with pytest.raises(ValueError, match="in both train_backgrounds and heldout_backgrounds"):
        frames_mod.make_frames(can, train_backgrounds=["skimage:coffee"], heldout_backgrounds=["skimage:coffee"])
    with pytest.raises(ValueError, match="train_backgrounds is empty"):
        frames_mod.make_frames(can, train_backgrounds=[], heldout_backgrounds=["skimage:coffee"])
    with pytest.raises(ValueError, match="no object pose fits"):
        frames_mod.make_frames(can, train_backgrounds=["skimage:coffee"], heldout_backgrounds=[],
                               cameras=frames_mod.FrameCameras(distance=(0.06, 0.07), resolution=(16, 16)))
    with pytest.raises(ValueError, match="unknown background"):
        frames_mod.make_frames(can, train_backgrounds=["skimage:nothing"], heldout_backgrounds=[],
                               cameras=frames_mod.FrameCameras(resolution=(16, 16)))


# ------------------------------------------------------------------------------------------------ frames.json


def test_save_and_load_frames_round_trip_exactly(frames_mod, small_set, tmp_path):
    _, fs = small_set
    path = frames_mod.save_frames(fs, tmp_path / "f")
    assert path.name == "frames.json"
    # One file per distinct background photo.
    assert len(list((tmp_path / "f" / "backgrounds").iterdir())) == 3
    back = frames_mod.load_frames(tmp_path / "f")
    assert len(back.train) == len(fs.train) and len(back.heldout) == len(fs.heldout)
    for a, b in zip(fs.train + fs.heldout, back.train + back.heldout):
        assert a.name == b.name and a.K == b.K
        assert torch.equal(a.obj2cam, b.obj2cam)
        assert torch.equal(a.mask, b.mask) and torch.equal(a.background, b.background) and torch.equal(a.image, b.image)


def _write_real_frame(folder, *, pose=None, mask_size=(6, 4), split="train", with_background=True):
    """A hand-made frames folder like a user brings (photo, mask, K, pose)."""
    folder.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.full((4, 6, 3), 100, np.uint8)).save(folder / "photo.png")
    Image.fromarray(np.zeros((mask_size[1], mask_size[0]), np.uint8)).save(folder / "mask.png")
    T = np.eye(4)
    T[2, 3] = -0.5
    entry = {"name": "kitchen", "split": split, "K": {"fx": 5.0, "fy": 5.0, "cx": 3.0, "cy": 2.0, "width": 6, "height": 4},
             "obj2cam": (T if pose is None else pose).tolist(), "mask": "mask.png", "image": "photo.png"}
    if with_background:
        entry["background"] = "photo.png"
    (folder / "frames.json").write_text(json.dumps({"version": 1, "frames": [entry]}))
    return folder


def test_load_frames_accepts_a_user_folder_with_only_photos(frames_mod, tmp_path):
    fs = frames_mod.load_frames(_write_real_frame(tmp_path / "u", split="heldout", with_background=False))
    assert fs.train == [] and len(fs.heldout) == 1
    fr = fs.heldout[0]
    assert fr.K == Intrinsics(fx=5.0, fy=5.0, cx=3.0, cy=2.0, width=6, height=4)
    assert torch.equal(fr.background, fr.image) and fr.mask.shape == (4, 6)


def test_load_frames_errors_name_the_file(frames_mod, tmp_path):
    with pytest.raises(FileNotFoundError, match="frames.json"):
        frames_mod.load_frames(tmp_path / "none")
    bad = np.eye(4)
    bad[0, 0] = 2.0
    with pytest.raises(ValueError, match=r"frames.json frame 0 \('kitchen'\): 'obj2cam' is not a rigid"):
        frames_mod.load_frames(_write_real_frame(tmp_path / "a", pose=bad))
    nan = np.eye(4)
    nan[0, 3] = np.nan
    (tmp_path / "b").mkdir()
    with pytest.raises(ValueError, match="NaN or inf"):
        frames_mod.load_frames(_write_real_frame(tmp_path / "b", pose=nan))
    with pytest.raises(ValueError, match=r"mask 'mask.png' is 5x4 but K is 6x4"):
        frames_mod.load_frames(_write_real_frame(tmp_path / "c", mask_size=(5, 4)))
    with pytest.raises(ValueError, match="split must be 'train' or 'heldout'"):
        frames_mod.load_frames(_write_real_frame(tmp_path / "d", split="val"))
    (tmp_path / "e").mkdir()
    _write_real_frame(tmp_path / "e")
    (tmp_path / "e" / "mask.png").unlink()
    with pytest.raises(FileNotFoundError, match="mask file .*mask.png does not exist"):
        frames_mod.load_frames(tmp_path / "e")


def test_save_frames_rejects_mismatched_sizes(frames_mod, tmp_path):
    K = Intrinsics(fx=5.0, fy=5.0, cx=3.0, cy=2.0, width=6, height=4)
    fr = Frame(background=torch.zeros(4, 6, 3), K=K, obj2cam=torch.eye(4), mask=torch.zeros(3, 6), name="x")
    with pytest.raises(ValueError, match="frame 'x' has background"):
        frames_mod.save_frames(FrameSet(train=[fr], heldout=[]), tmp_path)


# ------------------------------------------------------------------------------------------------ scene files


@pytest.mark.parametrize("scene", ["default", "ycb"])
def test_scene_files_match_the_functions_keywords(scene):
    import dataclasses
    import inspect
    import tomllib
    from pathlib import Path

    from codesign.data import frames, procedural, synth

    path = Path(__file__).resolve().parents[1] / "scenes" / f"{scene}.toml"
    cfg = tomllib.loads(path.read_text())
    views = {k: v for k, v in cfg["views"].items() if k != "heldout_every"}  # the split is the trainer's
    # Each key is a keyword of the function or a field of its cameras' settings.
    cams = {f.name for f in dataclasses.fields(synth.ViewCameras)}
    synth.ViewCameras(**{k: v for k, v in views.items() if k in cams})
    inspect.signature(synth.render_views).bind(None, **{k: v for k, v in views.items() if k not in cams})
    cams = {f.name for f in dataclasses.fields(frames.FrameCameras)}
    frames.FrameCameras(**{k: v for k, v in cfg["frames"].items() if k in cams})
    inspect.signature(frames.make_frames).bind(None, **{k: v for k, v in cfg["frames"].items() if k not in cams},
                                               seed=cfg["scene"]["seed"], base_dir=path.parent)
    assert not set(cfg["frames"]["train_backgrounds"]) & set(cfg["frames"]["heldout_backgrounds"])
    for spec in cfg["frames"]["train_backgrounds"] + cfg["frames"]["heldout_backgrounds"]:
        assert spec.removeprefix("skimage:") in SKIMAGE_BACKGROUNDS
    mesh_spec = cfg["object"]["mesh"]
    if not mesh_spec.startswith("procedural:"):
        from codesign.config import resolve_path, shared_dir

        if mesh_spec.startswith("shared:") and not (shared_dir() / mesh_spec.removeprefix("shared:")).is_file():
            pytest.skip(f"{mesh_spec} not found beside the checkout (../shared absent)")
        mesh_spec = str(resolve_path(mesh_spec, path.parent, what="mesh"))
    mesh = procedural.load_mesh(mesh_spec, base_dir=path.parent)
    np.testing.assert_allclose(mesh.extents, [0.068, 0.068, 0.102], atol=0.004)


def test_training_views_are_enlarged_when_the_frames_see_the_object_sharper(tmp_path):
    """views.match_frames: 32x32 views at 0.3 m resolve the tiny scene's object less finely than its 48x48 frames
    at 0.25-0.4 m; the views grow until they do (rounded up to a multiple of 8); the default scene (views finer
    than its frames) is left alone, and so is a scene that turns the option off."""
    import math

    from codesign.pipeline import build_frames, load_scene, views_matching_frames
    from tests import data_factories as F

    scene = load_scene(F.write_scene(tmp_path / "s"))
    fs = build_frames(scene)
    frames = fs.train + fs.heldout
    out, ratio = views_matching_frames(scene, frames, quiet=True)
    v = scene.cfg.views
    view_ppm = v.resolution[0] / (2 * math.tan(math.radians(v.fov_deg) / 2)) / v.distance
    expect = max(f.K.fx / float(-f.obj2cam[2, 3]) for f in frames) / view_ppm
    assert ratio == pytest.approx(expect) and ratio > 1
    w = out.cfg.views.resolution[0]
    assert w % 8 == 0 and v.resolution[0] * ratio <= w < v.resolution[0] * ratio + 8
    off = load_scene(F.write_scene(tmp_path / "off", views={**F.tiny_tables()["views"], "match_frames": False}))
    assert views_matching_frames(off, frames, quiet=True)[0].cfg.views.resolution == v.resolution

    from codesign.config import DEFAULT_SCENE

    default = load_scene(DEFAULT_SCENE)
    d_frames = build_frames(default)
    same, r = views_matching_frames(default, d_frames.train + d_frames.heldout, quiet=True)
    assert r < 1 and same.cfg.views.resolution == default.cfg.views.resolution
