"""Scene files (TOML) → frozen, self-validating config dataclasses.

One flat frozen dataclass per component; a scene file has one table per dataclass. The dataclasses are pydantic
dataclasses: every key's type, range and choices are declared on the field and checked whenever a config is
built (from a scene file, from ``--set``, or by ``dataclasses.replace``). Unknown tables or keys, wrong types
and out-of-range values raise :class:`codesign.errors.InputError` with one line naming the file, the table and
the key (``scene.toml [optimize].lam: must be >= 0 (got -0.3)``). Each key's docstring is its documentation
(``codesign keys`` lists them; ``--help`` of the commands that read a scene too).

Paths inside a scene file are resolved relative to the scene file's folder and refused when they escape it;
three prefixes name places that are not relative paths:

* ``procedural:can`` – the generated default can (``procedural:can?hue=120`` for another label hue);
* ``zoo:NAME`` – an estimator card of the bundled toy zoo (``estimators/NAME/card.toml``);
* ``shared:REL`` – a file under the shared asset folder (``$CODESIGN_SHARED`` or ``../shared`` beside the checkout).

Paths given on the command line (``--mesh``, ``--estimator``) are taken as they are.

Example:
    >>> cfg = load_config(DEFAULT_SCENE, parse_set(["optimize.lam=0.03"]))
    >>> cfg.views.count, cfg.optimize.lam
    (500, 0.03)
"""

import dataclasses
import os
import textwrap
import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal, get_args, get_origin

import annotated_types as at
from pydantic import ConfigDict, Field, Strict, TypeAdapter, ValidationError, model_validator
from pydantic.dataclasses import dataclass

from codesign.errors import InputError

__all__ = [
    "SceneCfg",
    "ObjectCfg",
    "ViewsCfg",
    "FramesCfg",
    "EstimatorCfg",
    "TrainCfg",
    "OptimizeCfg",
    "CrosscheckCfg",
    "Config",
    "load_config",
    "config_from_dict",
    "config_to_dict",
    "parse_set",
    "dotted_overrides",
    "merge_overrides",
    "describe_keys",
    "resolve_path",
    "REPO_ROOT",
    "SCENES_DIR",
    "ZOO_DIR",
    "DEFAULT_SCENE",
    "PRESETS",
    "TABLES",
]

REPO_ROOT = Path(__file__).resolve().parents[1]
SCENES_DIR = REPO_ROOT / "scenes"
ZOO_DIR = REPO_ROOT / "estimators"
DEFAULT_SCENE = SCENES_DIR / "default.toml"


def shared_dir() -> Path:
    """The shared asset folder: ``$CODESIGN_SHARED`` or ``../shared`` beside the checkout."""
    env = os.environ.get("CODESIGN_SHARED")
    return Path(env) if env else REPO_ROOT.parent / "shared"


# ------------------------------------------------------------------------------------------ value types

# Strict scalars: TOML's types are taken as they are (no "3" → 3, no true → 1); an integer is a valid float.
Int = Annotated[int, Strict()]
Float = Annotated[float, Strict()]
Bool = Annotated[bool, Strict()]
Str = Annotated[str, Strict()]
NonEmptyStr = Annotated[str, Strict(), at.MinLen(1)]
PosFloat = Annotated[float, Strict(), at.Gt(0)]
NonNegFloat = Annotated[float, Strict(), at.Ge(0)]

# Seed 001's own setting, next to our default: a preset is a table of [optimize] values, applied to the keys
# the scene file (or the command line) leaves unset. Code reads the keys, never the preset's name.
PRESETS: dict[str, dict[str, Any]] = {
    "default": {},
    "seed001": dict(
        lr=0.75, lam=1e-6, norm_reduce="norm", steps=1000, rays_per_step=12000, mode="colour", batch_frames=1,
        max_train_frames=1, pose_jitter_deg=0.0, pose_jitter_m=0.0, brightness=0.0, contrast=0.0, white_balance=0.0,
        noise_std=0.0, delta_e_weight=0.0, delta_e_pixel_max=0.0, tv_weight=0.0, loss="miss", composite="mask",
        coarse_to_fine=False,
    ),
}
PresetName = Literal[tuple(PRESETS)]  # type: ignore[valid-type]

LightName = Literal["uniform", "dim", "key_warm", "two_lights_cool"]
"""The named lights of :mod:`codesign.crosscheck.mitsuba` (its ``LIGHTS``; not imported here: it needs torch)."""

_TABLE = ConfigDict(extra="forbid", use_attribute_docstrings=True, allow_inf_nan=False)


def _fail(key: str, what: str):
    """Raise from a table's cross-key check: reported as ``[table].key: what``."""
    raise ValueError(f"{key}: {what}")


# ---------------------------------------------------------------------------------------------- tables


@dataclass(frozen=True, config=_TABLE)
class SceneCfg:
    name: Str = "scene"
    """Name shown in reports."""
    seed: Int = Field(0, ge=0)
    """One seed for every sampler (views, frames, training, co-design)."""


@dataclass(frozen=True, config=_TABLE)
class ObjectCfg:
    mesh: NonEmptyStr = "procedural:can"
    """Textured mesh: a path (OBJ/glTF with a UV texture) or ``procedural:can``."""


@dataclass(frozen=True, config=_TABLE)
class ViewsCfg:
    count: Int = Field(500, ge=2)
    """Number of synthesised views of the object for training the base NeRF (and held out from it)."""
    resolution: tuple[Annotated[int, Strict(), at.Ge(8)], Annotated[int, Strict(), at.Ge(8)]] = (128, 128)
    """View size [W, H] in pixels."""
    fov_deg: Float = Field(40.0, gt=0, lt=170)
    """Horizontal field of view of the view cameras."""
    distance: Float = Field(0.3, gt=0)
    """Camera distance from the object's centre (metres)."""
    layout: Literal["sphere", "hemisphere"] = "sphere"
    """Where the view cameras sit around the object."""
    heldout_every: Int = Field(25, ge=2)
    """Every k-th view (``i % k == 0``) is held out for evaluation (LLFF's llffhold). A dataset (``codesign train
    transforms.json`` or an LLFF folder: a capture without this project's split) holds out every 8th unless
    this is set, the LLFF / mip-NeRF 360 protocol."""
    supersample: Int = Field(2, ge=1, le=8)
    """Render each view at S x S samples per pixel: colour averaged in linear light, the mask the pixel's
    coverage (a camera's pixel integral, what Mitsuba's box filter renders; GL's sRGB mip-mapping blurs slanted
    surfaces view-dependently). 1: one MSAA colour sample and a binary pixel-centre mask. Default scene, 1500
    steps: 1 → 28.72, 2 → 29.09 dB held-out object PSNR; Mitsuba fidelity 2 → 25.5 dB."""
    match_frames: Bool = True
    """Enlarge ``resolution`` when the frames see the object sharper than the views would (pixels per metre
    at the object: a frame's focal length over the object's depth against the views' focal over ``distance``),
    so the base field is never blurrier than the frames need (``codesign optimize``; said on the console)."""


@dataclass(frozen=True, config=_TABLE)
class FramesCfg:
    resolution: tuple[Annotated[int, Strict(), at.Ge(16)], Annotated[int, Strict(), at.Ge(16)]] = (128, 128)
    """Frame size [W, H]: the estimator's input."""
    fov_deg: Float = Field(50.0, gt=0, lt=170)
    """Horizontal field of view of the frame camera."""
    train_backgrounds: tuple[NonEmptyStr, ...] = ("skimage:coffee", "skimage:chelsea", "skimage:astronaut")
    """Background photos the optimiser may use."""
    heldout_backgrounds: tuple[NonEmptyStr, ...] = ("skimage:stereo_motorcycle", "skimage:rocket")
    """Background photos used only for held-out evaluation."""
    per_background: Int = Field(4, ge=1)
    """Object poses per background photo."""
    distance: tuple[PosFloat, PosFloat] = (0.25, 0.4)
    """Range of object distances from the camera (metres)."""
    max_tilt_deg: Float = Field(30.0, ge=0, le=90)
    """Largest tilt of the object's axis away from upright."""
    yaw_deg: tuple[Float, Float] = (0.0, 360.0)
    """Range of the object's turn about its up axis: which side faces the camera (a label's front, say)."""
    path: Str = ""
    """Optional folder of real frames (frames.json from ``save_frames``) used instead of synthesised ones."""
    target_mask: Str = ""
    """What the estimator should find: empty for the object's silhouette, or a mask image in the texture's UV
    space (white = a logo, the label's text; any size, the mesh texture's UV layout) projected into each frame."""

    @model_validator(mode="after")
    def _check(self):
        near, far = self.distance
        if near > far:
            _fail("distance", f"must be [near, far] with 0 < near <= far (got {list(self.distance)})")
        low, high = self.yaw_deg
        if not 0.0 <= low <= high <= low + 360.0:
            _fail("yaw_deg", f"must be [low, high] with 0 <= low <= high <= low + 360 (got {list(self.yaw_deg)})")
        if not self.path:
            for key in ("train_backgrounds", "heldout_backgrounds"):
                if not getattr(self, key):
                    _fail(key, "must not be empty (or give path, a folder of real frames)")
        both = sorted(set(self.train_backgrounds) & set(self.heldout_backgrounds))
        if both:
            raise ValueError(f"a background is both in train_backgrounds and heldout_backgrounds (held-out must "
                             f"be unseen): {both[0]!r}")
        return self


@dataclass(frozen=True, config=_TABLE)
class EstimatorCfg:
    card: NonEmptyStr = "zoo:tinyseg_miss"
    """Estimator card (TOML) of the frozen model, or ``zoo:NAME``."""
    force: Bool = False
    """Accept an ONNX model whose converted module disagrees with onnxruntime beyond the tolerance."""


OBJECT_RAYS = (2048, 64)
"""``[train]`` ``batch_rays`` and ``n_samples`` left at 0 for an object-only field."""
WHOLE_SCENE_RAYS = (512, 128)
"""The same for a whole-scene (contracted) field."""


@dataclass(frozen=True, config=_TABLE)
class TrainCfg:
    field: Literal["fast", "vanilla"] = "fast"
    """Base field type: the fast grid field or seed 002's 8x256 MLP."""
    max_seconds: Float = Field(120.0, ge=0)
    """Wall-clock budget for training the base NeRF (0: only the step budget counts)."""
    steps: Int = Field(0, ge=0)
    """Step budget (0: only the time budget counts)."""
    batch_rays: Int = Field(0, ge=0)
    """Rays per training step; 0: the scene model's default (:meth:`rays`): 2048 for the object (default scene,
    180 s: 1024 → 29.1 dB, 2048 → 29.5, 4096 → 28.9, 8192 → 27.3), 512 for a whole scene (table-in-a-room
    capture, 128 samples, 120 s: 256 → 23.3 dB, 512 → 24.1, 1024 → 23.8; ``benchmarks/figures/scene_ablation.json``)."""
    lr: Float = Field(0.0, ge=0)
    """Learning rate (0: the field type's default)."""
    n_samples: Int = Field(0, ge=0)
    """Stratified samples per ray; 0: the scene model's default (:meth:`rays`): 64 for the object, 128 for a whole
    scene, half of them inside the contraction box (same capture, 2048 rays, 120 s: 64 → 22.7 dB, 128 → 23.2,
    256 → 21.6)."""
    n_importance: Int = Field(0, ge=0)
    """Extra hierarchical samples per ray."""
    density_levels: Int = Field(5, ge=0, le=8)
    """Fast field: how many of its 8 grid levels (coarsest first) feed the density; the rest feed colour only
    (smoother geometry, better held-out silhouettes). 0: all 8. Default scene, 1500 steps, random backgrounds,
    two seeds: 4 → 28.31 dB, 5 → 28.85 dB held-out object PSNR (6: 28.46, one seed)."""
    mlp_kernel: Literal["auto", "eager", "compiled", "fused"] = "auto"
    """Fast field: how its MLPs run while training: ``eager`` PyTorch, ``compiled`` (``torch.compile``, forward and
    backward fused around the GEMMs), ``fused`` (a C++ kernel built for this CPU that runs each MLP's layers,
    forward and backward, over cache-sized chunks of samples; float32 only), or ``auto``: whichever measures
    fastest on this machine and agrees with eager float32 (:func:`codesign.fields.kernels.choose_mlp_kernel`;
    measured once per machine and cached).
    A budget under 60 s or under 1000 steps uses eager float32 without measuring. Evaluation is float32."""
    mlp_precision: Literal["auto", "float32", "bfloat16"] = "auto"
    """Fast field: the MLPs' GEMMs while training in ``float32`` or ``bfloat16`` (fast on CPUs with AVX512-BF16 or
    AMX units, slow on others), or ``auto``: chosen by measurement with ``mlp_kernel``."""
    random_background: Bool = True
    """Composite each training ray (and its target pixel, through the mask) over a random colour, so a wrong
    opacity always costs colour error (default scene, 1500 steps: held-out object PSNR 28.14 → 28.46 dB)."""
    pixel_jitter: Bool = False
    """Cast each training ray through a random point of its pixel instead of its centre. The field then learns
    the views blurred by the pixel (its expectation over the jitter): for photos, with ``eval_supersample = 1``."""
    eval_supersample: Int = Field(1, ge=1, le=8)
    """Render held-out views with S x S rays per pixel, averaged (the pixel's area integral)."""
    downscale: Int = Field(0, ge=0, le=64)
    """``codesign train DATASET --downscale N``: train and evaluate on the dataset's images reduced by the integer
    factor N (area filter; intrinsics scaled with them; nerfstudio's ``images_N/`` copies when present), as
    nerfstudio's ``downscale_factor``. 0: the loader's default (1 for a transforms.json, NeRF's 8 for an LLFF
    folder). Scene files synthesise their views at ``views.resolution`` instead."""
    scene_model: Literal["auto", "object", "whole"] = "auto"
    """What the base field models. ``object``: the object alone, its opacity supervised by the masks, the rest
    the background colour (needs masks: a scene file's views have them; ``photos2dataset --auto-masks`` or a
    ``masks/`` folder beside the images give a capture them). ``whole``: the whole, unbounded scene (no masks
    used): the field contracts space beyond a box that holds the scene box and the cameras (L-inf, as nerfacto;
    :mod:`codesign.render.contraction`), with the occupancy grid in contracted space and samples out to far
    distances, linear in disparity beyond the box. ``auto``: chosen by the data: masks → ``object``; a
    forward-facing LLFF capture → NDC; otherwise ``whole``. ``codesign train --object-only / --whole-scene``
    set it."""
    distortion_weight: Float = Field(0.0, ge=0)
    """Whole-scene fields only (``scene_model`` whole): weight of mip-NeRF 360's distortion loss, which keeps
    each ray's weight in one compact stretch. 0: off, the default: on the table-in-a-room capture of
    ``benchmarks/bench_scene.py`` (300 steps) mip-NeRF 360's 0.01 gave 15.4 dB held-out against 17.9 dB
    without: in a short run it pulls every ray's weight onto one far slab, a backdrop that fits the training
    views and no other."""
    sfm_depth_weight: Float = Field(0.1, ge=0)
    """Whole-scene fields only: weight of DS-NeRF's depth loss at the structure-from-motion keypoints of a capture
    with a COLMAP model beside it (``sparse/`` as ``photos2dataset`` writes it, or ``sparse/0``): where a photo saw
    a triangulated point, its pixel's ray should end there (:func:`codesign.optim.priors.keypoint_depth_loss`).
    0: off. Table-in-a-room capture of ``benchmarks/bench_scene.py``, 2048 rays of 64 samples, 120 s: held-out
    whole-image PSNR 18.3 dB without, 22.6 dB at 0.01 and 22.7 dB at 0.1 (``benchmarks/figures/scene_ablation.json``)."""
    appearance_embedding: Bool = False
    """Give every training image its own affine colour transform of the object (NeRF-W's per-image appearance:
    a 3x3 matrix and an offset, centred over the images), trained with the field: photos of the object taken
    under different light or exposure. The field keeps the images' mean appearance; held-out views and the
    co-design render it without a transform. Toy ball, 16 views whose brightness differs by 0.65-1.1x: the
    training views fit at 33.1 dB with it, 26.9 dB without."""
    refine_poses: Bool = False
    """``codesign train DATASET --refine-poses``: refine the training cameras' poses jointly with a field first
    (:func:`codesign.pose.joint.train_joint`, by ``refine_poses_recipe``), then train the base field at the refined poses,
    optimise each held-out view's pose against it (test-time pose optimisation, as BARF / UP-NeRF evaluate),
    and write the refined poses and each camera's confidence next to the checkpoint
    (:mod:`codesign.stages.capture_poses`). transforms.json datasets with the fast field only."""
    refine_poses_recipe: Literal["sharp", "staged"] = "sharp"
    """How ``refine_poses`` trains: ``sharp`` (:func:`~codesign.pose.joint.sharp_stages`: the field fits the given
    poses for half the steps, then poses and field train together on the sharp images) for poses within a few
    pixels, as structure from motion gives them; ``staged`` (:func:`~codesign.pose.joint.default_stages`: blurred
    targets and the grid's levels opening coarse to fine, BARF-style) for poses several degrees off."""
    refine_poses_steps: Int = Field(0, ge=0)
    """Steps of the joint field + pose training of ``refine_poses`` (at least 4). 0: the recipe's own, 300 for
    ``sharp`` (its poses move for the second half only, at most about 0.1 deg per axis at 3e-4 decaying to 3e-6;
    exact poses drift more the longer it runs) and 1500 for ``staged``."""
    refine_poses_lr: Float = Field(0.0, ge=0)
    """Starting pose learning rate of that training (decays a hundredfold; Adam moves each camera's twist by about
    this much per step, radians about the scene's centre, whatever the gradient's size). 0: the recipe's own,
    3e-4 for ``sharp`` and 1e-3 (BARF's) for ``staged``. On 40 views of the default can at 128 px
    (``benchmarks/bench_refine_exact.py``), ``sharp`` at 3e-4 moves exact poses 0.03 deg in 300 steps and 0.07 deg
    in 1500, and takes cameras 3.27 deg off to 3.20 / 3.01 deg (``benchmarks/figures/refine_sharp*.json``);
    ``staged`` at 1e-3 moved exact poses 0.9-1.1 deg and took the 3.27 deg to 2.9 in 300 steps
    (``refine_exact_lr1e-3.json``, ``refine_noise2_lr1e-3.json``). ``sharp`` moves each camera by a fraction of its
    budget whatever its error: exact poses by 0.03 deg (the YCB can, whose lid pins the spin, alike), poses 0.49 deg
    off to 0.45 deg (``refine_sharp_budget_s20.json``); it does not correct errors larger than its budget."""
    depth_prior_weight: Float = Field(0.0, ge=0)
    """Weight of a scale- and shift-invariant depth loss (one least-squares scale and shift of the views' depth
    maps per image and batch, on the object's pixels): synthesised or monocular depth as a prior on the shape;
    needs views with depth (synthesised views have it). 0: off. Toy ball, 4 views, no mask loss: held-out depth
    error 0.23 → 0.13 m at 10; with the mask loss the silhouettes already pin the shape (6 views: 0.081 →
    0.079 m at 0.1, 0.10 m at 10: the loss also rewards flatter rendered depth)."""

    @model_validator(mode="after")
    def _check(self):
        if self.max_seconds <= 0 and self.steps <= 0:
            raise ValueError("give max_seconds or steps (both are 0: training would never stop)")
        if 0 < self.refine_poses_steps < 4:
            _fail("refine_poses_steps", f"must be 0 (the recipe's own) or at least 4 (got {self.refine_poses_steps})")
        if self.n_samples == 1:
            raise ValueError("n_samples must be 0 (the scene model's default) or at least 2")
        if self.mlp_kernel == "fused" and self.mlp_precision == "bfloat16":
            raise ValueError("mlp_kernel = 'fused' runs float32 only: set mlp_precision to 'float32' or 'auto'")
        return self

    def rays(self, whole_scene: bool) -> tuple[int, int]:
        """``(batch_rays, n_samples)`` with their 0s resolved: (2048, 64) for the object, (512, 128) for a whole
        scene, whose rays cross far more space (the room beyond the box as well as the object in it)."""
        dflt = WHOLE_SCENE_RAYS if whole_scene else OBJECT_RAYS
        return self.batch_rays or dflt[0], self.n_samples or dflt[1]


@dataclass(frozen=True, config=_TABLE)
class OptimizeCfg:
    preset: PresetName = "default"
    """A table of [optimize] values for the keys left unset (``PRESETS``). ``seed001`` reproduces NeRF-Frenemy's
    setting (Adam lr 0.75, λ 1e-6, 1000 steps, 12000 rays, one frame)."""
    mode: Literal["colour", "density", "both"] = "colour"
    """What the perturbation may change."""
    steps: Int = Field(150, ge=1)
    """Adam steps on the perturbation's parameters."""
    max_seconds: Float = Field(0.0, ge=0)
    """Wall-clock budget (0: none)."""
    lr: Float = Field(0.01, gt=0)
    """Adam learning rate."""
    lam: Float = Field(1e-2, ge=0)
    """λ: weight of the perturbation's norm (seed 001 eq. 1; RMS of Δ over the kept samples by default)."""
    norm_reduce: Literal["rms", "norm"] = "rms"
    """How the λ term reduces Δ over the kept samples: ``rms`` (ours) or ``norm``, the plain L2 norm (seed 001)."""
    delta_e_weight: Float = Field(0.05, ge=0)
    """Weight of the mean-CIEDE2000 penalty over object pixels."""
    delta_e_max: Float = Field(3.0, ge=0)
    """Hinge: penalise mean CIEDE2000 only above this (0: plain penalty)."""
    delta_e_pixel_max: Float = Field(10.0, ge=0)
    """Soft bound on each object pixel's CIEDE2000 (penalty above it; 0: none), so the change spreads out."""
    linf: Float = Field(0.0, ge=0, lt=1)
    """L∞ bound on the effective colour change, in sRGB units (0: none)."""
    tv_weight: Float = Field(0.0, ge=0)
    """Total variation of the perturbation."""
    palette_weight: Float = Field(0.0, ge=0)
    """Printable-palette penalty (distance to the sRGB gamut / palette)."""
    loss: Literal["auto", "miss", "soft_iou", "dice", "bce", "ce", "det"] = "auto"
    """Task loss. ``auto``: the estimator's task's default (segmentation ``bce``, classification ``ce``,
    detection ``det``). Segmentation: ``miss`` = seed 001 eq. 2 (mean 1 − p on target pixels), soft IoU, Dice,
    or BCE with false positives (−log p from the logits keeps a gradient where the estimator is confidently
    wrong, p ≈ 1e-15); ``ce``: −log p of the target class; ``det``: −log P(some box with IoU ≥ 0.5 finds
    the object), soft in the IoU (:func:`codesign.objectives.detection_loss`)."""
    fp_weight: Float = Field(1.0, ge=0)
    """BCE loss: weight of its false-positive term (the estimator's probability outside the target)."""
    balance_parts: Bool = False
    """BCE loss: average its inside term over each part of the target (each word of a text target) and then
    over the parts, so a small word weighs as much as a large one; off: over all target pixels at once."""
    part_softmax: Float = Field(0.0, ge=0)
    """With ``balance_parts``: τ > 0 (nats) replaces the mean over parts by the soft maximum
    τ·log mean exp(L_part / τ), leaning toward the worst-found word; 0: the plain mean."""
    batch_frames: Int = Field(4, ge=1)
    """Frames per step (expectation over transformations)."""
    max_train_frames: Int = Field(0, ge=0)
    """Optimise on only the first N optimisation frames (0: all; seed 001 used one)."""
    crop_scale: Float = Field(0.0, ge=0)
    """During co-design only, run the estimator on a square crop around the object (this many times its box),
    at the frame's scale, instead of the whole frame: a step then costs the object's neighbourhood, not the
    frame (a fully convolutional card, ``multiple_of``). Held-out scoring still reads whole frames. 0: off."""
    rays_per_step: Int = Field(0, ge=0)
    """Random rays inside the mask per frame and step (0: all rays of the object's box)."""
    pose_jitter_deg: Float = Field(2.0, ge=0, le=180)
    """Object-pose jitter (rotation) in the expectation."""
    pose_jitter_m: Float = Field(0.005, ge=0)
    """Object-pose jitter (translation, metres)."""
    jitter_variants: Int = Field(3, ge=1)
    """Cached jittered poses per frame (colour mode with the geometry cache)."""
    brightness: Float = Field(0.1, ge=0, le=1)
    """Photometric jitter: brightness range (half-width of the additive offset)."""
    contrast: Float = Field(0.1, ge=0, lt=1)
    """Photometric jitter: contrast range (half-width; the factor stays positive)."""
    white_balance: Float = Field(0.05, ge=0, lt=1)
    """Photometric jitter: per-channel gain range (half-width; the gains stay positive)."""
    noise_std: Float = Field(0.01, ge=0)
    """Photometric jitter: Gaussian pixel noise."""
    light_jitter: Float = Field(0.0, ge=0, le=1)
    """Lighting EOT: share of composites whose object is relit by a random ambient + 1-2 directional lights of
    2700-9500 K (``codesign.optim.eot.LightJitter``; 0: off, the scene's flat light only)."""
    coarse_to_fine: Bool = True
    """Open the perturbation's finer grid levels progressively (smooth changes first)."""
    use_cache: Bool = True
    """Cache the frozen base geometry per frame (colour mode only)."""
    composite: Literal["opacity", "mask"] = "opacity"
    """Composite the render over the photo by rendered opacity or by the frame's GT mask."""
    lambdas: tuple[NonNegFloat, ...] = ()
    """λ values for a Pareto sweep (``codesign optimize --sweep``)."""
    refine_object_pose: Bool = False
    """Before co-design, refine each frame's object pose by photometric alignment of the base render to the
    frame's photo inside its mask (pose plug-in; for frames whose object poses are noisy; needs frame images)."""
    refine_object_pose_steps: Int = Field(150, ge=1)
    """Adam steps of that refinement per frame."""

    @model_validator(mode="after")
    def _check(self):
        if 0.0 < self.crop_scale < 1.0:
            _fail("crop_scale", f"must be 0 (off) or >= 1 (the crop holds the whole object) (got {self.crop_scale:g})")
        return self


@dataclass(frozen=True, config=_TABLE)
class CrosscheckCfg:
    enabled: Bool = True
    """Render the baked mesh with Mitsuba 3 under several lights."""
    lights: tuple[LightName, ...] = Field(("uniform", "key_warm", "two_lights_cool"), min_length=1)
    """Named lighting conditions."""
    spp: Int = Field(16, ge=1)
    """Samples per pixel."""
    max_frames: Int = Field(0, ge=0)
    """Held-out frames to cross-check (0: all)."""


@dataclass(frozen=True, config=ConfigDict(extra="forbid"))
class Config:
    scene: SceneCfg = dataclasses.field(default_factory=SceneCfg)
    object: ObjectCfg = dataclasses.field(default_factory=ObjectCfg)
    views: ViewsCfg = dataclasses.field(default_factory=ViewsCfg)
    frames: FramesCfg = dataclasses.field(default_factory=FramesCfg)
    estimator: EstimatorCfg = dataclasses.field(default_factory=EstimatorCfg)
    train: TrainCfg = dataclasses.field(default_factory=TrainCfg)
    optimize: OptimizeCfg = dataclasses.field(default_factory=OptimizeCfg)
    crosscheck: CrosscheckCfg = dataclasses.field(default_factory=CrosscheckCfg)
    source: Str = ""
    """The scene file this config was read from (paths inside it are relative to its folder)."""

    @property
    def base_dir(self) -> Path:
        return Path(self.source).resolve().parent if self.source else Path.cwd()


TABLES: dict[str, type] = {f.name: f.type for f in dataclasses.fields(Config) if f.name != "source"}
"""Table name → its dataclass, in the order of a scene file."""

for _values in PRESETS.values():  # a preset is data: its keys must be [optimize] keys with valid values
    OptimizeCfg(**_values)
del _values

_CONFIG = TypeAdapter(Config)


# ------------------------------------------------------------------------------------ errors, one line


def _keys(table: str) -> list[str]:
    return [f.name for f in dataclasses.fields(TABLES[table])]


def _got(value: Any) -> str:
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_got(v) for v in value) + "]"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, dict):
        return "a table"
    return repr(value)


def _num(v: Any) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


_BOUNDS = {"greater_than_equal": (">=", "ge"), "greater_than": (">", "gt"), "less_than_equal": ("<=", "le"),
           "less_than": ("<", "lt")}
_EXPECTED = {"int_type": "an integer", "int_parsing": "an integer", "int_from_float": "an integer",
             "float_type": "a number", "float_parsing": "a number", "bool_type": "true or false",
             "bool_parsing": "true or false", "string_type": "a string", "tuple_type": "a list",
             "list_type": "a list"}


def _what(err: dict, value: Any) -> str:
    """What is wrong with one value, for a pydantic error."""
    kind, ctx = err["type"], err.get("ctx") or {}
    if kind in _BOUNDS:
        op, name = _BOUNDS[kind]
        return f"must be {op} {_num(ctx.get(name))} (got {_got(value)})"
    if kind in _EXPECTED:
        return f"expected {_EXPECTED[kind]}, got {_got(value)}"
    if kind == "literal_error":
        return f"must be one of {ctx.get('expected')} (got {_got(value)})"
    if kind == "finite_number":
        return f"must be a finite number (got {_got(value)})"
    if kind == "string_too_short":
        return "must not be empty"
    if kind == "too_short":
        return f"needs at least {ctx.get('min_length')} value(s), got {ctx.get('actual_length')}"
    msg = str(err.get("msg", kind)).removeprefix("Value error, ")
    return f"{msg} (got {_got(value)})"


def _table_type(table: str, key: str) -> Any:
    return TABLES[table].__pydantic_fields__[key].annotation


def _one_line(exc: ValidationError, where: str, raw: dict, from_cli: set[tuple[str, str]]) -> str:
    errors = exc.errors(include_url=False)
    err = errors[0]
    loc = tuple(err["loc"])
    more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
    kind = err["type"]
    if len(loc) == 1:
        table = str(loc[0])
        if kind in ("unexpected_keyword_argument", "extra_forbidden"):
            return f"{where}: unknown table [{table}] (known: {', '.join(TABLES)})"
        if kind in ("dataclass_type", "dataclass_args_type"):
            return f"{where}: [{table}] must be a table, got {_got(err['input'])}"
        msg = str(err.get("msg", kind)).removeprefix("Value error, ")
        key, sep, rest = msg.partition(": ")
        if sep and key in _keys(table):  # a cross-key check that names its key (_fail)
            return f"{where} [{table}].{key}: {rest}{more}"
        return f"{where} [{table}]: {msg}{more}"
    table, key, index = str(loc[0]), str(loc[1]), loc[2:]
    if kind in ("unexpected_keyword_argument", "extra_forbidden"):
        return f"{where} [{table}]: unknown key {key!r} (known: {', '.join(_keys(table))})"
    origin = " (from the command line)" if (table, key) in from_cli else ""
    value = raw.get(table, {}).get(key) if isinstance(raw.get(table), dict) else None
    tp = _table_type(table, key)
    if get_origin(tp) is tuple and isinstance(value, (list, tuple)):
        args = get_args(tp)
        fixed = not (len(args) == 2 and args[1] is Ellipsis)
        if fixed and (kind == "too_long" or (kind == "missing" and index)):
            return f"{where} [{table}].{key}{origin}: expected {len(args)} values, got {len(value)} ({_got(value)}){more}"
    item = value
    for i in index:
        item = item[i] if isinstance(item, (list, tuple)) and isinstance(i, int) and i < len(item) else err["input"]
    name = f"[{table}].{key}" + "".join(f"[{i}]" for i in index)
    return f"{where} {name}{origin}: {_what(err, item)}{more}"


# ------------------------------------------------------------------------------------ reading configs


def load_config(path: str | Path, overrides: dict[str, dict[str, Any]] | None = None) -> Config:
    """Read and validate a scene file; ``overrides`` maps table → {key: value} (e.g. from the CLI: they win
    over the file's values; see :func:`parse_set`)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"scene file not found: {path}")
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{path}: invalid TOML: {exc}") from None
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a UTF-8 text file") from None
    return config_from_dict(raw, source=str(path), overrides=overrides)


def config_from_dict(raw: dict, source: str = "", overrides: dict | None = None) -> Config:
    """Validate tables (as a scene file holds them) plus ``overrides`` into a :class:`Config`.

    A preset (``optimize.preset``) fills the [optimize] keys that neither the tables nor the overrides set.
    Raises :class:`InputError` with one line naming ``source``, the table and the key.
    """
    where = source or "<config>"
    raw = {k: dict(v) if isinstance(v, dict) else v for k, v in raw.items()}
    from_cli: set[tuple[str, str]] = set()
    for table, kv in (overrides or {}).items():
        if not isinstance(raw.get(table, {}), dict):
            continue  # the file's own [table] is not a table: reported below
        raw.setdefault(table, {}).update(kv)
        from_cli |= {(table, k) for k in kv}
    if "source" in raw:
        raise InputError(f"{where}: unknown table [source] (known: {', '.join(TABLES)})")
    opt = raw.get("optimize")
    if isinstance(opt, dict) and isinstance(opt.get("preset"), str) and opt["preset"] in PRESETS:
        # A preset sets its values, but keys written explicitly (in the file or on the command line) still win.
        raw["optimize"] = {**PRESETS[opt["preset"]], **opt}
    try:
        return _CONFIG.validate_python({**raw, "source": str(Path(source).resolve()) if source else ""})
    except ValidationError as exc:
        raise InputError(_one_line(exc, where, raw, from_cli)) from None


def config_to_dict(cfg: Config) -> dict[str, dict[str, Any]]:
    """The resolved config as TOML-ready tables (enough to rerun the run)."""
    out: dict[str, dict[str, Any]] = {}
    for name in TABLES:
        sec = dataclasses.asdict(getattr(cfg, name))
        out[name] = {k: list(v) if isinstance(v, tuple) else v for k, v in sec.items()}
    return out


# ----------------------------------------------------------------------------- command-line overrides


def _split_key(dotted: str, what: str) -> tuple[str, str]:
    table, sep, key = dotted.strip().partition(".")
    if not sep or not table or not key or "." in key:
        raise InputError(f"{what}: expected TABLE.KEY (e.g. optimize.lam), got {dotted.strip()!r}")
    if table not in TABLES:
        raise InputError(f"{what}: unknown table {table!r} (known: {', '.join(TABLES)})")
    if key not in _keys(table):
        raise InputError(f"{what}: unknown key {key!r} in [{table}] (known: {', '.join(_keys(table))})")
    return table, key


def _toml_value(text: str) -> Any:
    """``text`` as one TOML value (``0.3``, ``true``, ``[640, 480]``, ``"a b"``), else the bare string."""
    try:
        doc = tomllib.loads(f"v = {text}")
    except tomllib.TOMLDecodeError:
        return text
    return doc["v"] if set(doc) == {"v"} else text


def parse_set(items: list[str] | tuple[str, ...] | None) -> dict[str, dict[str, Any]]:
    """``--set TABLE.KEY=VALUE`` items → overrides {table: {key: value}} for :func:`load_config`.

    VALUE is read as a TOML value (``0.3``, ``true``, ``[640, 480]``, ``"text:3"``); what does not parse as one
    is taken as a bare string (``optimize.mode=both``), as is any text for a string key (``scene.name=2024``). Names are checked here (an unknown table or key is an
    :class:`InputError`); values are checked with the rest of the config. A later item wins over an earlier one.

        >>> parse_set(["optimize.lam=0.3", "frames.resolution=[640, 480]", "optimize.mode=both"])
        {'optimize': {'lam': 0.3, 'mode': 'both'}, 'frames': {'resolution': [640, 480]}}
    """
    out: dict[str, dict[str, Any]] = {}
    for item in items or ():
        dotted, sep, text = item.partition("=")
        what = f"--set {item!r}"
        if not sep:
            raise InputError(f"{what}: expected TABLE.KEY=VALUE (e.g. optimize.lam=0.3)")
        table, key = _split_key(dotted, what)
        value = _toml_value(text.strip())
        if _table_type(table, key) is str and not isinstance(value, str):
            value = text.strip()  # a string key takes the text as written (scene.name=2024)
        out.setdefault(table, {})[key] = value
    return out


def dotted_overrides(mapping: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """``{"optimize.lam": 0.3, ...}`` → overrides ``{"optimize": {"lam": 0.3}}`` (values taken as they are).

    For code that holds dotted keys (a sweep's search space, say); unknown names raise :class:`InputError`.
    """
    out: dict[str, dict[str, Any]] = {}
    for dotted, value in mapping.items():
        table, key = _split_key(str(dotted), f"config key {dotted!r}")
        out.setdefault(table, {})[key] = value
    return out


def merge_overrides(*layers: dict[str, dict[str, Any]] | None) -> dict[str, dict[str, Any]]:
    """Overrides merged table by table; a later layer wins key by key."""
    out: dict[str, dict[str, Any]] = {}
    for layer in layers:
        for table, kv in (layer or {}).items():
            out.setdefault(table, {}).update(kv)
    return out


# ------------------------------------------------------------------------------------- documentation


def _toml(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, (tuple, list)):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    return repr(value)


_OPS = ((at.Ge, "ge", ">="), (at.Gt, "gt", ">"), (at.Le, "le", "<="), (at.Lt, "lt", "<"))


def _bounds(metadata) -> str:
    parts = [f"{op} {_num(getattr(m, name))}" for m in metadata for cls, name, op in _OPS if isinstance(m, cls)]
    return " " + ", ".join(parts) if parts else ""


def _type_text(tp: Any, metadata=()) -> str:
    if get_origin(tp) is Annotated:
        base, *meta = get_args(tp)
        return _type_text(base, meta)
    if get_origin(tp) is Literal:
        return " | ".join(_toml(a) for a in get_args(tp))
    if get_origin(tp) is tuple:
        args = get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return f"[{_type_text(args[0])}, ...]"
        return "[" + ", ".join(_type_text(a) for a in args) + "]"
    return getattr(tp, "__name__", str(tp)) + _bounds(metadata)


def _first_sentence(doc: str) -> str:
    """Up to the first full stop outside brackets (a docstring's summary)."""
    flat, depth = " ".join(doc.replace("``", "`").split()), 0
    for i, ch in enumerate(flat):
        depth += {"(": 1, "[": 1, ")": -1, "]": -1}.get(ch, 0)
        if ch == "." and depth == 0 and (i + 1 == len(flat) or flat[i + 1] == " "):
            return flat[:i]
    return flat


def describe_keys(tables: list[str] | tuple[str, ...] | None = None, *, full: bool = False,
                  width: int = 110, summary_chars: int = 0) -> list[str]:
    """Lines documenting every key of ``tables`` (default: all) grouped by table:
    ``table.key  (type, default VALUE)  summary``, the summary being the docstring's first sentence (cut to
    ``summary_chars`` at a word, when given); ``full``: the whole docstring, wrapped to ``width``, below."""
    lines: list[str] = []
    for table in tables or TABLES:
        cls = TABLES[table]
        lines.append(f"[{table}]")
        for name, info in cls.__pydantic_fields__.items():
            default = info.default if info.default_factory is None else info.default_factory()
            tp = _type_text(info.annotation, info.metadata)
            head = f"  {table}.{name}  ({tp}, default {_toml(default)})"
            doc = " ".join((info.description or "").replace("``", "`").split())
            if not full:
                summary = _first_sentence(doc)
                if summary_chars and len(summary) > summary_chars:
                    summary = summary[: summary_chars].rsplit(" ", 1)[0].rstrip(",;:(") + " …"
                lines.append(f"{head}  {summary}")
            else:
                lines.append(head)
                lines += textwrap.wrap(doc, width=width, initial_indent="      ", subsequent_indent="      ")
    return lines


def resolve_path(spec: str, base_dir: Path, *, what: str, from_cli: bool = False) -> Path:
    """Resolve a path written in a scene file (relative to ``base_dir``) or given on the CLI.

    Scene-file paths that escape ``base_dir`` are refused (a scene file from elsewhere must not read
    arbitrary files); CLI paths are the user's own and are taken as given.
    """
    if spec.startswith("zoo:"):
        p = ZOO_DIR / spec[4:] / "card.toml"
    elif spec.startswith("shared:"):
        p = shared_dir() / spec[7:]
    elif from_cli:
        p = Path(spec).expanduser().resolve()
    else:
        p = (base_dir / spec).resolve()
        if base_dir.resolve() not in p.parents and p != base_dir.resolve():
            raise InputError(
                f"{what} path {spec!r} escapes the scene folder {base_dir}; give it on the command line instead"
            )
    if not p.exists():
        raise InputError(f"{what} not found: {p}")
    return p
