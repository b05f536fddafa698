"""How a scene's estimator fares on the object itself (mesh renders, no NeRF, no change) as one condition varies.

    python benchmarks/bench_condition.py [--scene scenes/real_model.toml] [--distances 0.4,0.5 0.6,0.9 1.0,1.2 1.3,1.6]
                                        [--out FILE]

For each range of object distances the scene's held-out frames are made again (same photos, poses and target),
composited from the mesh (pyrender, the scene's light), and scored with the scene's success criterion
(:func:`codesign.metrics.task_scores`): the share of frames where the estimator succeeds, its soft score and
IoU. This is how ``scenes/real_model.toml``'s condition was chosen: the distance at which the model stops
succeeding. Needs what the scene needs (``../shared`` for the YCB can).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", type=Path, default=REPO / "scenes" / "real_model.toml")
    ap.add_argument("--distances", nargs="+", default=["0.4,0.5", "0.6,0.9", "1.0,1.2", "1.3,1.6"])
    ap.add_argument("--quick", action="store_true", help="one range only (the scene's own)")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)

    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    import torch._dynamo  # noqa: F401  (before pyrender's EGL context)

    from codesign.pipeline import build_frames, load_scene, load_scene_estimator, score_frames
    from codesign.scoring import frames_tensors, targets

    base = load_scene(args.scene)
    est = load_scene_estimator(base)
    ranges = [tuple(float(v) for v in d.split(",")) for d in args.distances]
    if args.quick:
        ranges = [tuple(base.cfg.frames.distance)]
    rows = []
    for near, far in ranges:
        t0 = time.perf_counter()
        scene = load_scene(args.scene, {"frames": {"distance": [near, far]}})
        frames = build_frames(scene).heldout
        images = torch.stack([f.image for f in frames])
        sc = score_frames(est, images, targets(frames), silhouettes=frames_tensors(frames)[1])
        rows.append({"distance": [near, far], "frames": len(frames), "success_rate": float(sc["success"].mean()),
                     "mean_prob": float(sc["mean_prob"].mean()), "iou": float(sc["iou"].mean()),
                     "per_frame_success": [int(v) for v in sc["success"]], "seconds": time.perf_counter() - t0})
        print(f"distance {near}-{far} m: success {rows[-1]['success_rate']:.3f} over {len(frames)} frames, "
              f"soft score {rows[-1]['mean_prob']:.3f}, IoU {rows[-1]['iou']:.3f}", flush=True)
    from codesign.bench import git_commit

    commit = git_commit()
    doc = {"benchmark": "condition", "command": "python benchmarks/bench_condition.py " + " ".join(sys.argv[1:] if argv is None else argv),
           "commit": commit, "machine": f"{platform.machine()}, {os.cpu_count()} cores", "scene": str(args.scene),
           "estimator": str(base.card_path), "rows": rows}
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(doc, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
