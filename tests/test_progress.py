"""Progress on the long work (issue #25 item 10): view synthesis, baking, object-pose refinement and the
pipeline's stages show a tqdm bar on stderr, and none under ``quiet`` (the Mitsuba cross-check's bar is tested
in tests/test_crosscheck.py)."""

from __future__ import annotations

import pytest
import torch

from tests import data_factories as F


@pytest.fixture(scope="module")
def synth():
    from codesign.data import synth as module

    try:
        module.offscreen_renderer(8, 8)
    except Exception as e:  # noqa: BLE001 - any GL/EGL failure means "cannot render here"
        pytest.skip(f"pyrender cannot create a headless (EGL) OpenGL context: {type(e).__name__}: {e}")
    return module


def test_bar_goes_to_stderr_and_is_silent_when_disabled(capsys):
    from codesign.progress import bar

    assert list(bar(range(4), desc="counting", enabled=True)) == [0, 1, 2, 3]
    out, err = capsys.readouterr()
    assert "counting" in err and "/4" in err and out == ""
    assert list(bar(range(4), desc="counting", enabled=False)) == [0, 1, 2, 3]
    assert capsys.readouterr() == ("", "")


@pytest.mark.parametrize("progress", [True, False])
def test_render_views_shows_progress(synth, capsys, progress):
    from codesign.data.procedural import make_can

    capsys.readouterr()
    cameras = synth.ViewCameras(count=3, resolution=(16, 16))
    ds = synth.render_views(make_can(segments=16, texture_size=64), cameras=cameras, progress=progress)
    assert len(ds) == 3
    err = capsys.readouterr().err
    assert ("render views" in err and "/3" in err) if progress else err == ""


@pytest.mark.parametrize("progress", [True, False])
def test_bake_texture_shows_progress(capsys, progress):
    from codesign.bake import bake_texture
    from codesign.data.procedural import make_can

    can = make_can(segments=16, texture_size=64)
    capsys.readouterr()
    tex = bake_texture(lambda x: torch.zeros_like(x), can, texture_size=48, chunk=100, progress=progress)
    assert tex.size == (64, 64)
    err = capsys.readouterr().err
    assert "bake texture" in err if progress else err == ""


@pytest.mark.parametrize("progress", [True, False])
def test_refine_frame_poses_shows_progress(capsys, progress):
    from dataclasses import replace

    from codesign.pose import OBJECT_POSE_SCHEDULE, refine_frame_poses
    from tests._fields_standin import AABB, Ball, make_frame

    frames = [make_frame(16, 12, seed=i) for i in range(2)]
    frames = [replace(f, image=f.background.clone()) for f in frames]
    capsys.readouterr()
    schedule = replace(OBJECT_POSE_SCHEDULE, steps=1, n_rays=32)
    out, summary = refine_frame_poses(Ball(), frames, aabb=AABB, schedule=schedule, n_samples=8, progress=progress)
    assert len(out) == 2 and summary["frames"] == 2.0
    err = capsys.readouterr().err
    assert ("refine object poses" in err and "/2" in err) if progress else err == ""


@pytest.mark.parametrize("quiet", [False, True])
def test_synth_command_shows_view_synthesis_unless_quiet(synth, tmp_path, capsys, quiet):
    from codesign import pipeline

    scene = F.write_scene(tmp_path / "scene", views={"count": 4, "resolution": [16, 16], "heldout_every": 2})
    capsys.readouterr()
    pipeline.run_synth(scene, out=tmp_path / "out", quiet=quiet)
    err = capsys.readouterr().err
    assert ("render views" not in err) if quiet else ("render views" in err and "/4" in err)


@pytest.mark.slow
@pytest.mark.parametrize("quiet", [False, True])
def test_optimize_shows_the_bake_unless_quiet(synth, tmp_path, tmp_path_factory, capsys, quiet):
    """The bake stage (texture, check renders, baked-mesh renders) shows its bars; --quiet shows no bar at all."""
    from codesign import pipeline

    base = F.cached_base_checkpoint(tmp_path_factory)
    scene = F.write_scene(tmp_path / "scene", optimize={"steps": 1})
    capsys.readouterr()
    pipeline.run_optimize(scene, out=tmp_path / "run", base_checkpoint=base, quiet=quiet)
    err = capsys.readouterr().err
    if quiet:
        assert "bake" not in err and "it/s" not in err and "%|" not in err, err
    else:
        assert "bake texture" in err and "bake: render baked mesh" in err, err
