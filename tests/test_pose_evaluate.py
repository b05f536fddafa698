"""Where pose errors are (codesign.pose.evaluate): elevation, spin about an object's axis, grouping, floors."""

from __future__ import annotations

import math

import pytest
import torch

from codesign.geometry.lie import so3_exp
from codesign.pose.evaluate import (
    aligned_errors,
    azimuth_difference_deg,
    elevation_deg,
    elevation_groups,
    errors_by_elevation,
    errors_by_pinned,
    floor_errors,
    group_errors,
    object_axis_error_deg,
    spin_errors_deg,
)
from codesign.pose.spin import turn_about_axis
from tests._toy_scene import look_at

CENTRE = torch.tensor([0.1, -0.2, 0.3], dtype=torch.float64)
ELEVATIONS = [0.0, 20.0, -35.0, 50.0, 60.0, -70.0, 80.0, 10.0]


def _rig(centre=CENTRE, dist: float = 2.0) -> torch.Tensor:
    """(8, 4, 4) cameras looking at ``centre`` from the elevations above (deg) at spread azimuths, axis world z."""
    out = []
    for i, el in enumerate(ELEVATIONS):
        az, e = math.radians(47.0 * i), math.radians(el)
        eye = torch.tensor([math.cos(e) * math.cos(az), math.cos(e) * math.sin(az), math.sin(e)]) * dist
        out.append(look_at(eye.float() + centre.float(), centre.float()).double())
    return torch.stack(out)


def _similarity(c2w: torch.Tensor, R: torch.Tensor, s: float, t: torch.Tensor) -> torch.Tensor:
    out = c2w.clone()
    out[:, :3, :3] = R @ c2w[:, :3, :3]
    out[:, :3, 3] = s * (c2w[:, :3, 3] @ R.T) + t
    return out


def _tilted(c2w: torch.Tensor, R: torch.Tensor) -> torch.Tensor:
    """The rig and its centre turned rigidly by R about the origin."""
    return _similarity(c2w, R, 1.0, torch.zeros(3, dtype=torch.float64))


R_TILT = so3_exp(torch.tensor([0.4, -0.9, 0.3], dtype=torch.float64))


def test_elevation_is_measured_from_the_equator_about_the_objects_axis():
    c2w = _rig()
    torch.testing.assert_close(elevation_deg(c2w, CENTRE), torch.tensor(ELEVATIONS, dtype=torch.float64).abs(),
                               atol=1e-4, rtol=0)
    groups = elevation_groups(c2w, CENTRE)
    assert list(groups) == ["below_55_deg", "above_55_deg"]
    assert groups["above_55_deg"].tolist() == [abs(e) >= 55 for e in ELEVATIONS]
    assert (groups["below_55_deg"] == ~groups["above_55_deg"]).all()
    assert elevation_groups(c2w, CENTRE, limit=30)["above_30_deg"].sum() == 5
    # The same rig turned as a whole, with its axis: the same elevations.
    tilted = _tilted(c2w, R_TILT)
    torch.testing.assert_close(elevation_deg(tilted, R_TILT @ CENTRE, axis=R_TILT[:, 2]), elevation_deg(c2w, CENTRE))
    with pytest.raises(ValueError, match="non-zero"):
        elevation_deg(c2w, CENTRE, axis=(0.0, 0.0, 0.0))


@pytest.mark.parametrize("tilt", [False, True])
def test_azimuth_difference_is_the_turn_about_the_axis_wrapped(tilt):
    c2w = _rig()
    turns = torch.tensor([0.0, 5.0, -12.0, 90.0, 179.0, 190.0, -30.0, 2.5], dtype=torch.float64)
    axis, centre = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64), CENTRE
    if tilt:
        c2w, axis, centre = _tilted(c2w, R_TILT), R_TILT[:, 2], R_TILT @ CENTRE
    turned = turn_about_axis(c2w, torch.deg2rad(turns), axis, centre)
    want = torch.remainder(turns + 180.0, 360.0) - 180.0  # 190 -> -170
    torch.testing.assert_close(azimuth_difference_deg(turned, c2w, centre, axis), want, atol=1e-6, rtol=0)
    # A shift along the axis or a tilt towards it changes no azimuth.
    lifted = turned.clone()
    lifted[:, :3, 3] += 0.3 * axis
    torch.testing.assert_close(azimuth_difference_deg(lifted, c2w, centre, axis), want, atol=1e-6, rtol=0)


def test_aligned_and_spin_errors_forgive_a_similarity_of_the_whole_rig_only():
    true = _rig()
    moved = _similarity(true, R_TILT, 1.7, torch.tensor([0.5, 0.1, -2.0], dtype=torch.float64))
    rot, dist = aligned_errors(moved, true)
    assert float(rot.max()) < 1e-4 and float(dist.max()) < 1e-6
    assert float(spin_errors_deg(moved, true, CENTRE).abs().max()) < 1e-4
    assert float(azimuth_difference_deg(moved, true, CENTRE).abs().max()) > 1.0  # unaligned, the rig's turn shows
    # One camera of eight spun by 10 deg about the can's axis: it has the largest spin error, less the part the
    # alignment to all eight centres takes up (about 3 deg here); the others share that part (most where they are
    # near the axis, at 70-80 deg elevation, where a small shift is a large turn).
    spun = moved.clone()
    spun[3] = turn_about_axis(moved[3], torch.tensor(math.radians(10.0), dtype=torch.float64), R_TILT[:, 2],
                              R_TILT @ CENTRE * 1.7 + torch.tensor([0.5, 0.1, -2.0], dtype=torch.float64))
    spin = spin_errors_deg(spun, true, CENTRE)
    others = spin[torch.arange(8) != 3].abs()
    assert int(spin.abs().argmax()) == 3 and 6.0 < float(spin[3]) < 10.0 and float(others.mean()) < 2.5
    rot, _ = aligned_errors(spun, true)
    assert int(rot.argmax()) == 3


def test_group_errors_count_mean_median_and_relative_centre_error_per_nonempty_group():
    rot = torch.tensor([1.0, 2.0, 3.0, 10.0])
    dist = torch.tensor([0.01, 0.02, 0.03, 0.04])
    groups = {"a": torch.tensor([True, True, True, False]), "b": torch.tensor([False, False, False, True]),
              "none": torch.zeros(4, dtype=torch.bool)}
    out = group_errors(rot, dist, 0.1, groups)
    assert list(out) == ["a", "b"]  # an empty group is left out
    assert out["a"] == pytest.approx({"count": 3, "rot_mean_deg": 2.0, "rot_median_deg": 2.0, "trans_mean": 0.2})
    assert out["b"] == pytest.approx({"count": 1, "rot_mean_deg": 10.0, "rot_median_deg": 10.0, "trans_mean": 0.4})
    with pytest.raises(ValueError, match="size"):
        group_errors(rot, dist, 0.0, groups)


def test_errors_by_elevation_put_the_lid_cameras_errors_above_the_limit():
    true = _rig()
    est = true.clone()
    above = elevation_groups(true, CENTRE)["above_55_deg"]
    for i in torch.nonzero(above).flatten().tolist():  # the cameras above 55 deg turned in place by 4 deg
        est[i, :3, :3] = so3_exp(torch.tensor([0.0, math.radians(4.0), 0.0], dtype=torch.float64)) @ est[i, :3, :3]
    out = errors_by_elevation(est, true, CENTRE, size=0.14)
    assert out["above_55_deg"]["count"] == int(above.sum()) == 3
    assert out["above_55_deg"]["rot_mean_deg"] == pytest.approx(4.0, abs=0.2)
    assert out["below_55_deg"]["rot_mean_deg"] < 0.2
    rot, dist = aligned_errors(est, true)
    assert out == group_errors(rot, dist, 0.14, elevation_groups(true, CENTRE))


def test_floor_errors_are_measured_in_the_true_frame_with_the_spin_of_each_group():
    true = _rig()
    spins = torch.tensor([2.0, -2.0, 1.0, 0.0, 6.0, -6.0, 3.0, 1.0], dtype=torch.float64)
    settled = turn_about_axis(true, torch.deg2rad(spins), (0.0, 0.0, 1.0), CENTRE)
    out = floor_errors(settled, true, CENTRE, size=0.14)
    assert list(out) == ["all", "below_55_deg", "above_55_deg"]
    assert out["all"]["count"] == 8 and out["all"]["spin_abs_mean_deg"] == pytest.approx(float(spins.abs().mean()))
    assert out["above_55_deg"]["spin_abs_mean_deg"] == pytest.approx(5.0)  # cameras 4, 5, 6
    assert out["all"]["rot_mean_deg"] == pytest.approx(float(spins.abs().mean()), rel=1e-6)
    # No alignment: a rig moved as a whole is an error here (it is none after alignment).
    shifted = true.clone()
    shifted[:, :3, 3] += torch.tensor([0.014, 0.0, 0.0], dtype=torch.float64)
    assert floor_errors(shifted, true, CENTRE, size=0.14)["all"]["trans_mean"] == pytest.approx(0.1)
    assert float(aligned_errors(shifted, true)[1].max()) < 1e-9


def test_errors_by_pinned_split_by_the_bound_and_rank_it_against_the_errors():
    true = _rig()
    tilt = torch.tensor([0.2, 0.5, 0.1, 3.0, 4.0, 0.3, 5.0, 0.4])
    est = true.clone()
    for i, deg in enumerate(tilt.tolist()):
        est[i, :3, :3] = so3_exp(torch.tensor([math.radians(deg), 0.0, 0.0], dtype=torch.float64)) @ est[i, :3, :3]
    std = tilt * 0.5  # a bound that ranks the cameras as their errors do
    out = errors_by_pinned(std, est, true, 0.14, limit=1.0)
    assert out["pinned"]["count"] == 5 and out["not_pinned"]["count"] == 3
    assert out["not_pinned"]["rot_mean_deg"] > 3.0 > 1.0 > out["pinned"]["rot_mean_deg"]
    assert out["spearman_std_vs_rot_error"] > 0.9
    assert errors_by_pinned(-std, est, true, 0.14, limit=-1.0)["spearman_std_vs_rot_error"] < -0.9


def test_object_axis_error_ignores_the_spin_about_the_axis():
    T = torch.eye(4, dtype=torch.float64)
    T[:3, 3] = torch.tensor([0.0, 0.0, -0.4], dtype=torch.float64)
    spun, tilted = T.clone(), T.clone()
    spun[:3, :3] = so3_exp(torch.tensor([0.0, 0.0, 1.1], dtype=torch.float64))
    tilted[:3, :3] = so3_exp(torch.tensor([math.radians(7.0), 0.0, 0.0], dtype=torch.float64)) @ spun[:3, :3]
    assert object_axis_error_deg(spun, T) == pytest.approx(0.0, abs=1e-5)
    assert object_axis_error_deg(tilted, T) == pytest.approx(7.0, abs=1e-6)
