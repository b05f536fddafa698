"""codesign train DATASET --refine-poses (codesign.stages.capture_poses): the refined poses written in the input's
format load back bit for bit, bad input is one line, and a run on a tiny capture writes the poses its base field
was trained at, every camera's confidence, the warning and the metrics."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch

from codesign.cli import main
from codesign.data.blender import load_transforms, write_transforms
from codesign.data.types import ViewDataset
from codesign.geometry.camera import Intrinsics
from codesign.geometry.lie import se3_exp
from codesign.io import load_checkpoint
from codesign.stages.capture_poses import write_refined_transforms

from tests.data_factories import write_llff, write_scene
from tests.test_pose import AABB, orbit, render_set

def _capture(folder: Path, n: int = 12, res: int = 24) -> tuple[Path, torch.Tensor]:
    """The textured blob of tests/test_pose.py seen by ``n`` cameras, written as a transforms.json with masks.
    Returns the json and the poses."""
    K = Intrinsics.from_fov(math.radians(40), res, res)
    c2w = orbit(n)
    images, masks = render_set(c2w, K)
    return write_transforms(ViewDataset(images=images, intrinsics=[K] * n, c2w=c2w, masks=masks, aabb=AABB * 1.3),
                            folder), c2w


def test_refined_poses_load_back_bit_exact_with_the_input_keys(tmp_path):
    src, _ = _capture(tmp_path / "ds", n=4, res=8)
    ds = load_transforms(src)
    g = torch.Generator().manual_seed(0)
    xi = torch.cat([0.01 * torch.randn(4, 3, generator=g), 0.05 * torch.randn(4, 3, generator=g)], -1)
    refined = (ds.c2w.double() @ se3_exp(xi.double())).float()  # float32 entries with no short decimal form
    refined[:, 3] = torch.tensor([0.0, 0.0, 0.0, 1.0])
    out = write_refined_transforms(src, refined, tmp_path / "run" / "checkpoints" / "transforms.json")
    back = load_transforms(out)
    assert back.c2w.dtype == torch.float32 and back.c2w.equal(refined)
    assert back.images.equal(ds.images) and back.masks.equal(ds.masks) and back.aabb.equal(ds.aabb)
    before, after = json.loads(src.read_text()), json.loads(out.read_text())
    assert set(after) == set(before)
    assert [set(f) for f in after["frames"]] == [set(f) for f in before["frames"]]
    assert all(Path(f["file_path"]).is_absolute() for f in after["frames"])
    assert not list(out.parent.glob("*.tmp*"))  # written atomically: no temporary left beside it


def test_refine_poses_on_a_scene_file_or_llff_is_one_line(tmp_path, capsys):
    scene = write_scene(tmp_path)
    assert main(["train", str(scene), "--refine-poses", "--out", str(tmp_path / "a")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "transforms.json" in err and "scene file" in err
    llff = write_llff(tmp_path / "llff", n=3)
    assert main(["train", str(llff), "--refine-poses", "--out", str(tmp_path / "b")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "LLFF" in err and "transforms.json" in err
    src, _ = _capture(tmp_path / "ds", n=3, res=8)
    assert main(["train", str(src), "--refine-poses", "--field", "vanilla", "--out", str(tmp_path / "c")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--field fast" in err
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists() and not (tmp_path / "c").exists()


def _few_test_time_steps(monkeypatch) -> None:
    """The held-out views' test-time pose optimisation in a few steps instead of its 150 (nine tenths of these
    runs' time): the plumbing is what these tests check, not where the poses end up."""
    from codesign.stages import capture_poses

    monkeypatch.setattr(capture_poses, "TEST_TIME_STEPS", 5)


def test_refine_poses_run_writes_poses_confidence_and_metrics(tmp_path, capsys, monkeypatch):
    """The plumbing on a 9-view, 8 px capture (a few steps: what the recipe reaches is measured elsewhere): the
    poses the base field was trained at are the ones written, bit for bit; every camera has its confidence; the
    warning names exactly the cameras marked open; the metrics sit beside the usual ones."""
    _few_test_time_steps(monkeypatch)
    src, _ = _capture(tmp_path / "ds", n=9, res=8)
    run = tmp_path / "run"
    rc = main(["train", str(src), "--refine-poses", "--steps", "4", "--set", "train.refine_poses_steps=8",
               "--set", "train.batch_rays=256", "--set", "train.n_samples=16", "--no-video", "--out", str(run)])
    err = capsys.readouterr().err
    assert rc == 0
    m = json.loads((run / "metrics.json").read_text())
    assert m["pose"]["refined"] is True and m["pose"]["steps"] == 8 and m["pose"]["test_time_steps"] == 5
    assert math.isfinite(m["pose"]["mean_correction_deg"]) and math.isfinite(m["pose"]["mean_correction_m"])
    for key in ("psnr", "psnr_test_time_pose", "psnr_full", "psnr_full_test_time_pose", "ssim_test_time_pose"):
        assert math.isfinite(m["heldout"][key])
    trained = load_checkpoint(run / "checkpoints" / "capture_poses.pt")["c2w"]
    written = load_transforms(Path(m["pose"]["transforms"]))
    train_idx = [i for i in range(9) if i % 8]
    assert written.c2w[train_idx].equal(trained[train_idx])  # the poses the checkpoint's field was trained at
    assert len(written) == 9 and written.images.equal(load_transforms(src).images)
    cams = json.loads(Path(m["pose"]["confidence"]).read_text())["cameras"]
    assert [c["name"] for c in cams] == load_transforms(src).names
    assert [c["split"] for c in cams] == ["heldout" if i % 8 == 0 else "train" for i in range(9)]
    assert all(c["rotation_std_deg"] > 0 and c["translation_std"] > 0 for c in cams)
    open_names = [c["name"] for c in cams if c["open"]]
    assert m["pose"]["open_cameras"] == open_names
    warned = [line for line in err.splitlines() if "leave the pose" in line]
    assert len(warned) == (1 if open_names else 0)
    assert all(name in warned[0] for name in open_names)
    plain = tmp_path / "plain"
    assert main(["train", str(src), "--steps", "2", "--set", "train.batch_rays=64", "--no-video", "-q",
                 "--out", str(plain)]) == 0
    assert json.loads((plain / "metrics.json").read_text())["pose"] == {"refined": False}


def test_refine_poses_on_a_capture_without_masks_trains_the_whole_scene(tmp_path, monkeypatch):
    """Without masks (a real capture's usual case) the recipe runs on the contracted whole-scene field."""
    _few_test_time_steps(monkeypatch)
    src, _ = _capture(tmp_path / "ds", n=9, res=8)
    meta = json.loads(src.read_text())
    for frame in meta["frames"]:
        frame.pop("mask_path")
    src.write_text(json.dumps(meta))
    run = tmp_path / "run"
    assert main(["train", str(src), "--refine-poses", "--steps", "4", "--set", "train.refine_poses_steps=8",
                 "--set", "train.batch_rays=256", "--set", "train.n_samples=16", "--no-video", "-q",
                 "--out", str(run)]) == 0
    m = json.loads((run / "metrics.json").read_text())
    assert m["scene"]["model"] == "whole" and m["pose"]["refined"] is True
    assert math.isfinite(m["heldout"]["psnr_full_test_time_pose"])
    written = load_transforms(Path(m["pose"]["transforms"]))
    trained = load_checkpoint(run / "checkpoints" / "capture_poses.pt")["c2w"]
    assert written.masks is None and written.c2w[1:8].equal(trained[1:8])


def test_a_drift_of_the_whole_camera_set_is_taken_out(tmp_path, monkeypatch):
    """The images pin the cameras only up to a similarity of the whole set: joint training that moved every camera
    by one rotation, shift and scale about the scene (here forced) gives back the given poses, and the drift is
    reported as such, not as corrections."""
    from codesign.geometry.align import pose_errors
    from codesign.geometry.lie import so3_exp
    from codesign.pose.refine import PoseRefiner

    _few_test_time_steps(monkeypatch)
    src, c2w = _capture(tmp_path / "ds", n=9, res=8)
    R = so3_exp(torch.tensor([0.02, -0.03, 0.05], dtype=torch.float64))  # 3.53 deg

    plain = PoseRefiner.corrected_poses

    def drifted(self, poses=None):  # the joint stage's refiner (7 training cameras), not the test-time one's
        if self.n_cameras != 7:
            return plain(self, poses)
        out = self.poses.double().clone()
        out[:, :3, :3] = R @ out[:, :3, :3]
        out[:, :3, 3] = 1.1 * out[:, :3, 3] @ R.T + torch.tensor([0.01, 0.0, -0.02], dtype=torch.float64)
        return out.to(self.poses.dtype)

    monkeypatch.setattr("codesign.pose.joint.train_joint", lambda *args, **kwargs: None)  # the drift alone
    monkeypatch.setattr(PoseRefiner, "corrected_poses", drifted)
    run = tmp_path / "run"
    assert main(["train", str(src), "--refine-poses", "--steps", "2", "--set", "train.refine_poses_steps=4",
                 "--set", "train.batch_rays=64", "--set", "train.n_samples=8", "--no-video", "-q",
                 "--out", str(run)]) == 0
    m = json.loads((run / "metrics.json").read_text())["pose"]
    written = load_transforms(Path(m["transforms"]))
    rot, dist = pose_errors(written.c2w[1:8].double(), load_transforms(src).c2w[1:8].double())  # training views
    assert float(rot.max()) < 1e-3 and float(dist.max()) < 1e-5
    assert m["mean_correction_deg"] < 1e-3
    assert m["frame_drift_deg"] == pytest.approx(3.53, abs=0.01) and m["frame_drift_scale"] == pytest.approx(1.1, rel=1e-4)


def test_refining_exact_poses_leaves_them_within_five_hundredths_of_a_degree(tmp_path, monkeypatch):
    """Issue 21: ``--refine-poses`` on a capture whose poses are already right (12 views of the textured blob at
    32 px, the default ``sharp`` recipe, 200 joint steps) moves no training camera by more than 0.05 deg (measured
    here: 0.015-0.029 deg; the ``staged`` recipe moves the same cameras 0.9-2.5 deg)."""
    from codesign.geometry.align import pose_errors

    _few_test_time_steps(monkeypatch)
    src, c2w = _capture(tmp_path / "ds", n=12, res=32)
    run = tmp_path / "run"
    assert main(["train", str(src), "--refine-poses", "--steps", "2", "--set", "train.refine_poses_steps=200",
                 "--set", "train.batch_rays=1024", "--set", "train.n_samples=24", "--no-video", "-q",
                 "--out", str(run)]) == 0
    m = json.loads((run / "metrics.json").read_text())["pose"]
    train_idx = [i for i in range(12) if i % 8]
    rot, _ = pose_errors(load_transforms(Path(m["transforms"])).c2w[train_idx].double(), c2w[train_idx].double())
    assert float(rot.max()) < 0.05, rot
    assert m["max_correction_deg"] < 0.05


def test_a_training_view_turned_ten_degrees_is_named_and_no_other(tmp_path, monkeypatch, capsys):
    """Issue 21: one training camera of a 12-view, 32 px capture turned 10 deg about its own vertical axis in the
    file is the one camera the run names poorly explained, in metrics.json, in pose_confidence.json and in one
    warning line (with the hint to the staged recipe); the held-out views, judged against their own split, are not."""
    from codesign.geometry.lie import so3_exp

    _few_test_time_steps(monkeypatch)
    src, _ = _capture(tmp_path / "ds", n=12, res=32)
    meta = json.loads(src.read_text())
    T = torch.tensor(meta["frames"][3]["transform_matrix"], dtype=torch.float64)
    T[:3, :3] = T[:3, :3] @ so3_exp(torch.tensor([0.0, math.radians(10.0), 0.0], dtype=torch.float64))
    meta["frames"][3]["transform_matrix"] = T.tolist()
    src.write_text(json.dumps(meta))
    run = tmp_path / "run"
    assert main(["train", str(src), "--refine-poses", "--steps", "200", "--set", "train.refine_poses_steps=200",
                 "--set", "train.batch_rays=1024", "--set", "train.n_samples=24", "--no-video",
                 "--out", str(run)]) == 0
    err = capsys.readouterr().err
    m = json.loads((run / "metrics.json").read_text())["pose"]
    name = load_transforms(src).names[3]
    assert m["poorly_explained_cameras"] == [name]
    cams = json.loads(Path(m["confidence"]).read_text())["cameras"]
    assert [c["name"] for c in cams if c["poorly_explained"]] == [name]
    warned = [line for line in err.splitlines() if "poorly" in line]
    assert len(warned) == 1 and name in warned[0] and "refine_poses_recipe=staged" in warned[0]
