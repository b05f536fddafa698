"""The procedural can: size and axis, determinism, UV layout, OBJ round trip, mesh specs and their errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from codesign.data.procedural import can_texture, load_mesh, make_can, mesh_aabb


def test_can_matches_ycb_size_and_axis():
    can = make_can()
    np.testing.assert_allclose(can.extents, [0.068, 0.068, 0.102], atol=1e-9)
    np.testing.assert_allclose(np.asarray(can.bounds).mean(0), 0.0, atol=1e-9)
    # Outward winding: the signed volume is that of the cylinder (less the polygon's missing slivers).
    assert can.volume == pytest.approx(np.pi * 0.034**2 * 0.102, rel=0.01)


def test_can_is_deterministic_and_hue_changes_texture():
    a = make_can(seed=3, texture_size=128)
    b = make_can(seed=3, texture_size=128)
    assert np.asarray(a.visual.material.image).tobytes() == np.asarray(b.visual.material.image).tobytes()
    np.testing.assert_array_equal(a.visual.uv, b.visual.uv)
    other_seed = np.asarray(make_can(seed=4, texture_size=128).visual.material.image)
    assert not np.array_equal(np.asarray(a.visual.material.image), other_seed)
    # The hue sets the label's main band: dominant channel blue at 210 deg, green at 120 deg.
    blue = np.asarray(can_texture(label_hue_deg=210.0, texture_size=96), dtype=float)
    green = np.asarray(can_texture(label_hue_deg=120.0, texture_size=96), dtype=float)
    row = int(0.75 * (96 - 32))  # inside the second main band of the label (the atlas's top 2/3)
    assert blue[row, :, 2].mean() > blue[row, :, 1].mean() > blue[row, :, 0].mean()
    assert green[row, :, 1].mean() > green[row, :, 0].mean() + 0.3 * 255


def test_side_uvs_follow_angle_and_height_with_a_duplicated_seam():
    can = make_can(segments=16)
    v, uv = np.asarray(can.vertices), np.asarray(can.visual.uv)
    side = np.isclose(np.hypot(v[:, 0], v[:, 1]), 0.034) & (uv[:, 1] >= 1 / 3 - 1e-9)
    angle = np.mod(np.arctan2(v[side, 1], v[side, 0]), 2 * np.pi)
    u = uv[side, 0]
    # u = angle / 2 pi, except the seam's duplicate column at u = 1 (angle 0).
    seam = np.isclose(u, 1.0)
    np.testing.assert_allclose(u[~seam], angle[~seam] / (2 * np.pi), atol=1e-9)
    assert seam.sum() == 2 and np.isclose(u, 0.0).sum() == 2
    frac = (v[side, 2] + 0.051) / 0.102
    np.testing.assert_allclose(uv[side, 1], 1 / 3 + frac * 2 / 3, atol=1e-9)
    # Caps live below the label's region of the atlas.
    assert np.all(uv[~side, 1] <= 1 / 3 + 1e-9)


def test_obj_export_and_load_keep_uvs_and_texture(tmp_path):
    can = make_can(texture_size=64, segments=12)
    can.export(tmp_path / "can.obj")
    back = load_mesh("can.obj", base_dir=tmp_path)
    np.testing.assert_allclose(back.vertices, can.vertices, atol=1e-6)
    np.testing.assert_allclose(back.visual.uv, can.visual.uv, atol=1e-6)
    np.testing.assert_array_equal(back.faces, can.faces)
    np.testing.assert_array_equal(np.asarray(back.visual.material.image.convert("RGB")), np.asarray(can.visual.material.image))


def test_procedural_spec_options():
    can = load_mesh("procedural:can?hue=120&segments=8&texture_size=64")
    assert len(can.faces) == 4 * 8
    ref = make_can(label_hue_deg=120.0, segments=8, texture_size=64)
    np.testing.assert_array_equal(np.asarray(can.visual.material.image), np.asarray(ref.visual.material.image))


@pytest.mark.parametrize(
    "spec, match",
    [
        ("procedural:cube", "unknown procedural object"),
        ("procedural:can?colour=red", "unknown option 'colour'"),
        ("procedural:can?hue=blue", "is not a float"),
    ],
)
def test_bad_procedural_specs_raise(spec, match):
    with pytest.raises(ValueError, match=match):
        load_mesh(spec)


def test_missing_file_and_untextured_mesh_raise(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.obj"):
        load_mesh("nope.obj", base_dir=tmp_path)
    trimesh.creation.box().export(tmp_path / "box.obj")
    with pytest.raises(ValueError, match="no UV texture"):
        load_mesh(str(tmp_path / "box.obj"))


def test_mesh_aabb_contains_mesh_with_padding():
    can = make_can(segments=8)
    box = mesh_aabb(can)
    assert box.shape == (2, 3) and box.dtype == torch.float32
    v = torch.as_tensor(can.vertices, dtype=torch.float32)
    assert torch.all(v > box[0]) and torch.all(v < box[1])
    np.testing.assert_allclose((box[1] - box[0]).numpy(), can.extents + 2 * 0.05 * 0.102, rtol=1e-5)


def test_ycb_can_shares_the_axis_convention(ycb_can):
    mesh = load_mesh(str(ycb_can / "textured.obj"))
    ext = np.asarray(mesh.extents)
    # Both cans stand along +z with the same size.
    np.testing.assert_allclose(ext, make_can().extents, atol=0.004)


def test_gltf_scene_with_one_textured_mesh_loads_in_place(tmp_path):
    can = make_can(texture_size=64, segments=12)
    scene = trimesh.Scene()
    T = np.eye(4)
    T[:3, 3] = [0.1, 0.0, 0.0]
    scene.add_geometry(can, transform=T)
    scene.export(tmp_path / "can.glb")
    back = load_mesh(str(tmp_path / "can.glb"))
    np.testing.assert_allclose(np.asarray(back.bounds).mean(0), [0.1, 0.0, 0.0], atol=1e-6)
    assert back.visual.uv.shape == (len(back.vertices), 2)
    scene.add_geometry(make_can(texture_size=64, segments=12))
    scene.export(tmp_path / "two.glb")
    with pytest.raises(ValueError, match="holds 2 meshes"):
        load_mesh(str(tmp_path / "two.glb"))
