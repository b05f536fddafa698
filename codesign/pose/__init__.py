"""Pose-refinement plug-in (BARF / UP-NeRF style): per-camera or per-object se(3) corrections applied to rays,
coarse-to-fine, warm-up and learning-rate schedules as callbacks, evaluation after Procrustes alignment with
test-time pose optimisation, and (from :mod:`codesign.optim.priors`, where base-field training turns them on)
the depth / appearance priors.

Typical joint refinement of noisy training cameras (the recipe of ``benchmarks/bench_pose.py``)::

    centre = 0.5 * (ds.aabb[0] + ds.aabb[1])
    refiner = PoseRefiner(len(ds), mode="camera", poses=ds.c2w, pivot=centre, translation_scale=distance)
    field = GridField(aabb=ds.aabb, grid=GridSpec(n_levels=6, base_res=8, finest_res=64, log2_table_size=None))
    result = train_field(field, ds, TrainSchedule(steps=800, lr=1e-2), occupancy=OccupancySettings(enabled=False),
                         losses=LossSettings(mask_loss_weight=1.0), hooks=TrainHooks(
                             ray_transform=refiner, extra_param_groups=[refiner.param_group(1e-3, lr_decay=0.1)],
                             callbacks=[GridCoarseToFine(field), PoseWarmup(refiner, until=0.2)]))
    metrics = pose_metrics(refiner.corrected_poses(), true_c2w, object_size=...)

What the measurements behind it showed: autograd pose gradients through the real renderer agree with central
finite differences (cosine > 0.99 per camera); poses refined from step 0 drift while the field is still
empty (Adam makes full-size steps of near-random gradients), hence the warm-up; on an object with a symmetry
axis (the can) each camera's spin about that axis is only pinned by fine print, which dominates the standard
errors (see :func:`pose_metrics_modulo_spin`).

A staged alternative (:func:`train_joint`, :mod:`codesign.pose.joint`): blurred targets with the grid's
coarse levels first, sharpening over stages. Its targets' halo must fit inside the field's box (grow the box
by ~3 blur sigmas at the object's distance), or the poses run away to make room for it.

For large noise (BARF's 0.15): :func:`aim_at_silhouettes` (:mod:`codesign.pose.init`) first turns each camera
onto the object as its mask places it (closed form; removes pan and tilt), and :func:`polish_poses`
(:mod:`codesign.pose.recipes`) ends with Levenberg-Marquardt pose rounds over every pixel against the frozen
field (:func:`levenberg_marquardt_poses`, :mod:`codesign.pose.gauss_newton`), alternated with field refits
(``benchmarks/bench_pose.py joint --init silhouette --polish 2``). A field trained on a camera memorises that
camera's image at whatever pose it was given, so LM against it leaves the error in place;
:func:`cross_fit_poses` (:mod:`codesign.pose.recipes`) refines each fold of cameras against fresh fields
trained without it, and :func:`search_spin` (:mod:`codesign.pose.spin`) orbits a camera about an object's
symmetry axis to the best of a grid of angles when the spin error is beyond the print's basin
(``joint --cross-fit 3 --spin-rounds 2``). :func:`pose_information` gives each camera's Cramer-Rao covariance
of its twist given a field and its least pinned axis: it flags directions an image does not constrain at all,
but on the default can its values are far below the errors reached (model error, not pixel noise, limits the
poses there). :mod:`codesign.pose.evaluate` measures the result: errors after alignment, modulo spin,
split by the cameras' elevation, against the floor reached from the true poses.
"""

from codesign.pose.evaluate import (
    PoseMetrics,
    heldout_psnr,
    init_test_poses,
    pose_metrics,
    pose_metrics_modulo_spin,
    psnr,
    similarity_inverse_apply,
    test_time_optimize,
)
from codesign.pose.gauss_newton import (
    LMResult,
    LMSchedule,
    PoseInformation,
    ResidualRays,
    levenberg_marquardt_poses,
    pose_information,
)
from codesign.pose.init import SilhouetteAim, aim_at_silhouettes
from codesign.pose.joint import JointStage, blur_views, default_stages, sharp_stages, train_joint
from codesign.pose.recipes import CrossFitResult, PolishResult, PolishSchedule, cross_fit_poses, polish_poses
from codesign.optim.priors import (
    AppearanceTransform,
    DepthPriorLoss,
    align_scale_shift,
    grouped_scale_shift_invariant_depth_loss,
    scale_shift_invariant_depth_loss,
)
from codesign.pose.refine import (
    OBJECT_POSE_SCHEDULE,
    PhotometricResult,
    PhotometricSchedule,
    PoseMode,
    PoseRefiner,
    mask_box,
    optimize_poses_photometric,
    refine_frame_poses,
    refine_object_pose,
)
from codesign.pose.spin import SpinGrid, SpinSearchResult, search_spin, turn_about_axis
from codesign.pose.schedule import (
    CoarseToFine,
    GridCoarseToFine,
    PoseLRSchedule,
    PoseWarmup,
    c2f_rho,
    exponential_lr,
    find_encodings,
    grid_level_weights,
)

__all__ = [
    "PoseRefiner",
    "PoseMode",
    "PhotometricResult",
    "PhotometricSchedule",
    "OBJECT_POSE_SCHEDULE",
    "optimize_poses_photometric",
    "mask_box",
    "refine_object_pose",
    "refine_frame_poses",
    "CoarseToFine",
    "GridCoarseToFine",
    "grid_level_weights",
    "PoseWarmup",
    "PoseLRSchedule",
    "c2f_rho",
    "exponential_lr",
    "find_encodings",
    "PoseMetrics",
    "pose_metrics",
    "pose_metrics_modulo_spin",
    "similarity_inverse_apply",
    "init_test_poses",
    "test_time_optimize",
    "psnr",
    "heldout_psnr",
    "JointStage",
    "default_stages",
    "sharp_stages",
    "blur_views",
    "train_joint",
    "SilhouetteAim",
    "aim_at_silhouettes",
    "LMResult",
    "LMSchedule",
    "ResidualRays",
    "PolishResult",
    "PolishSchedule",
    "levenberg_marquardt_poses",
    "polish_poses",
    "CrossFitResult",
    "cross_fit_poses",
    "SpinGrid",
    "SpinSearchResult",
    "search_spin",
    "turn_about_axis",
    "PoseInformation",
    "pose_information",
    "align_scale_shift",
    "scale_shift_invariant_depth_loss",
    "grouped_scale_shift_invariant_depth_loss",
    "DepthPriorLoss",
    "AppearanceTransform",
]

# Its name starts with "test_"; keep pytest from collecting the re-export.
test_time_optimize.__test__ = False  # type: ignore[attr-defined]
