"""Pose-refinement plug-in (BARF / UP-NeRF style): per-camera or per-object se(3) corrections applied to rays,
coarse-to-fine and learning-rate schedules as callbacks, evaluation after Procrustes alignment with test-time
pose optimisation, and optional depth / appearance priors.

Typical joint refinement of noisy training cameras::

    refiner = PoseRefiner(len(ds), mode="camera", poses=ds.c2w)
    result = train_field(field, ds, steps=..., ray_transform=refiner,
                         extra_param_groups=[refiner.param_group(lr=3e-3)],
                         callbacks=[CoarseToFine(field)])
    metrics = pose_metrics(refiner.corrected_poses(), true_c2w, object_size=...)
"""

from codesign.pose.evaluate import (
    PoseMetrics,
    heldout_psnr,
    init_test_poses,
    pose_metrics,
    psnr,
    similarity_inverse_apply,
    test_time_optimize,
)
from codesign.pose.priors import (
    AppearanceTransform,
    DepthPriorLoss,
    align_scale_shift,
    grouped_scale_shift_invariant_depth_loss,
    scale_shift_invariant_depth_loss,
)
from codesign.pose.refine import (
    PhotometricResult,
    PoseMode,
    PoseRefiner,
    mask_box,
    optimize_poses_photometric,
    refine_object_pose,
)
from codesign.pose.schedule import CoarseToFine, PoseLRSchedule, c2f_rho, exponential_lr, find_encodings

__all__ = [
    "PoseRefiner",
    "PoseMode",
    "PhotometricResult",
    "optimize_poses_photometric",
    "mask_box",
    "refine_object_pose",
    "CoarseToFine",
    "PoseLRSchedule",
    "c2f_rho",
    "exponential_lr",
    "find_encodings",
    "PoseMetrics",
    "pose_metrics",
    "similarity_inverse_apply",
    "init_test_poses",
    "test_time_optimize",
    "psnr",
    "heldout_psnr",
    "align_scale_shift",
    "scale_shift_invariant_depth_loss",
    "grouped_scale_shift_invariant_depth_loss",
    "DepthPriorLoss",
    "AppearanceTransform",
]

# Its name starts with "test_"; keep pytest from collecting the re-export.
test_time_optimize.__test__ = False  # type: ignore[attr-defined]
