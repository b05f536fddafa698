"""Scene files (TOML) → frozen config dataclasses, with strict validation.

One flat frozen dataclass per component; a scene file has one table per dataclass. Unknown tables or keys,
wrong types and out-of-range values raise :class:`codesign.errors.InputError` naming the file and the key.

Paths inside a scene file are resolved relative to the scene file's folder and refused when they escape it;
three prefixes name places that are not relative paths:

* ``procedural:can`` – the generated default can (``procedural:can?hue=120`` for another label hue);
* ``zoo:NAME`` – an estimator card of the bundled toy zoo (``estimators/NAME/card.toml``);
* ``shared:REL`` – a file under the shared asset folder (``$CODESIGN_SHARED`` or ``../shared`` beside the checkout).

Paths given on the command line (``--mesh``, ``--estimator``) are taken as they are.

Example:
    >>> cfg = load_config(DEFAULT_SCENE)
    >>> cfg.views.count
    100
"""

from __future__ import annotations

import dataclasses
import os
import tomllib
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Literal, get_args, get_origin, get_type_hints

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
    "resolve_path",
    "REPO_ROOT",
    "SCENES_DIR",
    "ZOO_DIR",
    "DEFAULT_SCENE",
    "PRESETS",
]

REPO_ROOT = Path(__file__).resolve().parents[1]
SCENES_DIR = REPO_ROOT / "scenes"
ZOO_DIR = REPO_ROOT / "estimators"
DEFAULT_SCENE = SCENES_DIR / "default.toml"


def shared_dir() -> Path:
    """The shared asset folder: ``$CODESIGN_SHARED`` or ``../shared`` beside the checkout."""
    env = os.environ.get("CODESIGN_SHARED")
    return Path(env) if env else REPO_ROOT.parent / "shared"


@dataclass(frozen=True)
class SceneCfg:
    name: str = "scene"
    """Name shown in reports."""
    seed: int = 0
    """One seed for every sampler (views, frames, training, co-design)."""


@dataclass(frozen=True)
class ObjectCfg:
    mesh: str = "procedural:can"
    """Textured mesh: a path (OBJ/glTF with a UV texture) or ``procedural:can``."""


@dataclass(frozen=True)
class ViewsCfg:
    count: int = 500
    """Number of synthesised views of the object for training the base NeRF (and held out from it)."""
    resolution: tuple[int, int] = (128, 128)
    """View size [W, H] in pixels."""
    fov_deg: float = 40.0
    """Horizontal field of view of the view cameras."""
    distance: float = 0.3
    """Camera distance from the object's centre (metres)."""
    layout: Literal["sphere", "hemisphere"] = "sphere"
    """Where the view cameras sit around the object."""
    heldout_every: int = 25
    """Every k-th view is held out for evaluation (LLFF's llffhold)."""
    supersample: int = 2
    """Render each view at S x S samples per pixel: colour averaged in linear light, the mask the pixel's
    coverage (a camera's pixel integral, what Mitsuba's box filter renders; GL's sRGB mip-mapping blurs slanted
    surfaces view-dependently). 1: one MSAA colour sample and a binary pixel-centre mask. Default scene, 1500
    steps: 1 → 28.72, 2 → 29.09 dB held-out object PSNR; Mitsuba fidelity 2 → 25.5 dB."""
    match_frames: bool = True
    """Enlarge ``resolution`` when the frames see the object sharper than the views would (pixels per metre
    at the object: a frame's focal length over the object's depth against the views' focal over ``distance``),
    so the base field is never blurrier than the frames need (``codesign optimize``; said on the console)."""


@dataclass(frozen=True)
class FramesCfg:
    resolution: tuple[int, int] = (128, 128)
    """Frame size [W, H]: the estimator's input."""
    fov_deg: float = 50.0
    """Horizontal field of view of the frame camera."""
    train_backgrounds: tuple[str, ...] = ("skimage:coffee", "skimage:chelsea", "skimage:astronaut")
    """Background photos the optimiser may use."""
    heldout_backgrounds: tuple[str, ...] = ("skimage:stereo_motorcycle", "skimage:rocket")
    """Background photos used only for held-out evaluation."""
    per_background: int = 4
    """Object poses per background photo."""
    distance: tuple[float, float] = (0.25, 0.4)
    """Range of object distances from the camera (metres)."""
    max_tilt_deg: float = 30.0
    """Largest tilt of the object's axis away from upright."""
    yaw_deg: tuple[float, float] = (0.0, 360.0)
    """Range of the object's turn about its up axis: which side faces the camera (a label's front, say)."""
    path: str = ""
    """Optional folder of real frames (frames.json from ``save_frames``) used instead of synthesised ones."""
    target_mask: str = ""
    """What the estimator should find: empty for the object's silhouette, or a mask image in the texture's UV
    space (white = a logo, the label's text; any size, the mesh texture's UV layout) projected into each frame."""


@dataclass(frozen=True)
class EstimatorCfg:
    card: str = "zoo:tinyseg_miss"
    """Estimator card (TOML) of the frozen model, or ``zoo:NAME``."""
    force: bool = False
    """Accept an ONNX model whose converted module disagrees with onnxruntime beyond the tolerance."""


@dataclass(frozen=True)
class TrainCfg:
    field: Literal["fast", "vanilla"] = "fast"
    """Base field type: the fast grid field or seed 002's 8x256 MLP."""
    max_seconds: float = 120.0
    """Wall-clock budget for training the base NeRF."""
    steps: int = 0
    """Step budget (0: only the time budget counts)."""
    batch_rays: int = 2048
    """Rays per training step (default scene, 180 s: 1024 → 29.1 dB, 2048 → 29.5, 4096 → 28.9, 8192 → 27.3)."""
    lr: float = 0.0
    """Learning rate (0: the field type's default)."""
    n_samples: int = 64
    """Stratified samples per ray."""
    n_importance: int = 0
    """Extra hierarchical samples per ray."""
    density_levels: int = 5
    """Fast field: how many of its 8 grid levels (coarsest first) feed the density; the rest feed colour only
    (smoother geometry, better held-out silhouettes). 0: all 8. Default scene, 1500 steps, random backgrounds,
    two seeds: 4 → 28.31 dB, 5 → 28.85 dB held-out object PSNR (6: 28.46, one seed)."""
    random_background: bool = True
    """Composite each training ray (and its target pixel, through the mask) over a random colour, so a wrong
    opacity always costs colour error (default scene, 1500 steps: held-out object PSNR 28.14 → 28.46 dB)."""
    pixel_jitter: bool = False
    """Cast each training ray through a random point of its pixel instead of its centre. The field then learns
    the views blurred by the pixel (its expectation over the jitter): for photos, with ``eval_supersample = 1``."""
    eval_supersample: int = 1
    """Render held-out views with S x S rays per pixel, averaged (the pixel's area integral)."""


@dataclass(frozen=True)
class OptimizeCfg:
    preset: Literal["default", "seed001"] = "default"
    """``seed001`` reproduces NeRF-Frenemy's setting (Adam lr 0.75, λ 1e-6, 1000 steps, 12000 rays, one frame)."""
    mode: Literal["colour", "density", "both"] = "colour"
    """What the perturbation may change."""
    steps: int = 150
    """Adam steps on the perturbation's parameters."""
    max_seconds: float = 0.0
    """Wall-clock budget (0: none)."""
    lr: float = 0.01
    """Adam learning rate."""
    lam: float = 1e-2
    """λ: weight of the perturbation's norm (seed 001 eq. 1; RMS of Δ over the kept samples by default)."""
    delta_e_weight: float = 0.05
    """Weight of the mean-CIEDE2000 penalty over object pixels."""
    delta_e_max: float = 3.0
    """Hinge: penalise mean CIEDE2000 only above this (0: plain penalty)."""
    delta_e_pixel_max: float = 10.0
    """Soft bound on each object pixel's CIEDE2000 (penalty above it; 0: none), so the change spreads out."""
    linf: float = 0.0
    """L∞ bound on the effective colour change (0: none)."""
    tv_weight: float = 0.0
    """Total variation of the perturbation."""
    palette_weight: float = 0.0
    """Printable-palette penalty (distance to the sRGB gamut / palette)."""
    loss: Literal["auto", "miss", "soft_iou", "dice", "bce", "ce", "det"] = "auto"
    """Task loss. ``auto``: the estimator's task's default (segmentation ``bce``, classification ``ce``,
    detection ``det``). Segmentation: ``miss`` = seed 001 eq. 2 (mean 1 − p on target pixels), soft IoU, Dice,
    or BCE with false positives (−log p from the logits keeps a gradient where the estimator is confidently
    wrong, p ≈ 1e-15); ``ce``: −log p of the target class; ``det``: −log P(some box with IoU ≥ 0.5 finds
    the object), soft in the IoU (:func:`codesign.objectives.detection_loss`)."""
    fp_weight: float = 1.0
    """BCE loss: weight of its false-positive term (the estimator's probability outside the target)."""
    batch_frames: int = 4
    """Frames per step (expectation over transformations)."""
    crop_scale: float = 0.0
    """During co-design only, run the estimator on a square crop around the object (this many times its box),
    at the frame's scale, instead of the whole frame: a step then costs the object's neighbourhood, not the
    frame (a fully convolutional card, ``multiple_of``). Held-out scoring still reads whole frames. 0: off."""
    rays_per_step: int = 0
    """Random rays inside the mask per frame and step (0: all rays of the object's box)."""
    pose_jitter_deg: float = 2.0
    """Object-pose jitter (rotation) in the expectation."""
    pose_jitter_m: float = 0.005
    """Object-pose jitter (translation, metres)."""
    jitter_variants: int = 3
    """Cached jittered poses per frame (colour mode with the geometry cache)."""
    brightness: float = 0.1
    """Photometric jitter: brightness range."""
    contrast: float = 0.1
    """Photometric jitter: contrast range."""
    white_balance: float = 0.05
    """Photometric jitter: per-channel gain range."""
    noise_std: float = 0.01
    """Photometric jitter: Gaussian pixel noise."""
    light_jitter: float = 0.0
    """Lighting EOT: share of composites whose object is relit by a random ambient + 1-2 directional lights of
    2700-9500 K (``codesign.optim.eot.LightJitter``; 0: off, the scene's flat light only)."""
    coarse_to_fine: bool = True
    """Open the perturbation's finer grid levels progressively (smooth changes first)."""
    use_cache: bool = True
    """Cache the frozen base geometry per frame (colour mode only)."""
    composite: Literal["opacity", "mask"] = "opacity"
    """Composite the render over the photo by rendered opacity or by the frame's GT mask."""
    lambdas: tuple[float, ...] = ()
    """λ values for a Pareto sweep (``codesign optimize --sweep``)."""
    refine_object_pose: bool = False
    """Before co-design, refine each frame's object pose by photometric alignment of the base render to the
    frame's photo inside its mask (pose plug-in; for frames whose object poses are noisy; needs frame images)."""
    refine_object_pose_steps: int = 150
    """Adam steps of that refinement per frame."""


@dataclass(frozen=True)
class CrosscheckCfg:
    enabled: bool = True
    """Render the baked mesh with Mitsuba 3 under several lights."""
    lights: tuple[str, ...] = ("uniform", "key_warm", "two_lights_cool")
    """Named lighting conditions."""
    spp: int = 16
    """Samples per pixel."""
    max_frames: int = 0
    """Held-out frames to cross-check (0: all)."""


@dataclass(frozen=True)
class Config:
    scene: SceneCfg = field(default_factory=SceneCfg)
    object: ObjectCfg = field(default_factory=ObjectCfg)
    views: ViewsCfg = field(default_factory=ViewsCfg)
    frames: FramesCfg = field(default_factory=FramesCfg)
    estimator: EstimatorCfg = field(default_factory=EstimatorCfg)
    train: TrainCfg = field(default_factory=TrainCfg)
    optimize: OptimizeCfg = field(default_factory=OptimizeCfg)
    crosscheck: CrosscheckCfg = field(default_factory=CrosscheckCfg)
    source: str = ""
    """The scene file this config was read from (paths inside it are relative to its folder)."""

    @property
    def base_dir(self) -> Path:
        return Path(self.source).resolve().parent if self.source else Path.cwd()


# Seed 001's own setting, next to our default.
PRESETS: dict[str, dict[str, Any]] = {
    "default": {},
    "seed001": dict(
        lr=0.75, lam=1e-6, steps=1000, rays_per_step=12000, mode="colour", batch_frames=1,
        pose_jitter_deg=0.0, pose_jitter_m=0.0, brightness=0.0, contrast=0.0, white_balance=0.0,
        noise_std=0.0, delta_e_weight=0.0, delta_e_pixel_max=0.0, tv_weight=0.0, loss="miss", composite="mask", coarse_to_fine=False,
    ),
}


def _coerce(value: Any, tp: Any, where: str) -> Any:
    origin = get_origin(tp)
    if origin is Literal:
        if value not in get_args(tp):
            raise InputError(f"{where}: {value!r} is not one of {', '.join(map(repr, get_args(tp)))}")
        return value
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise InputError(f"{where}: expected a list, got {type(value).__name__}")
        args = get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], where) for v in value)
        if len(value) != len(args):
            raise InputError(f"{where}: expected {len(args)} values, got {len(value)}")
        return tuple(_coerce(v, a, where) for v, a in zip(value, args))
    if tp is bool:
        if not isinstance(value, bool):
            raise InputError(f"{where}: expected true/false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise InputError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise InputError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise InputError(f"{where}: expected a string, got {value!r}")
        return value
    return value


def _section(cls: type, table: Any, where: str):
    if not isinstance(table, dict):
        raise InputError(f"{where}: expected a table")
    hints = get_type_hints(cls)
    names = {f.name for f in fields(cls)}
    unknown = sorted(set(table) - names)
    if unknown:
        raise InputError(f"{where}: unknown key {unknown[0]!r} (known: {', '.join(sorted(names))})")
    kwargs = {k: _coerce(v, hints[k], f"{where}.{k}") for k, v in table.items()}
    return cls(**kwargs)


def _validate(cfg: Config, where: str) -> None:
    checks = [
        (cfg.views.count >= 2, "views.count must be at least 2"),
        (all(r >= 8 for r in cfg.views.resolution), "views.resolution must be at least 8 x 8"),
        (0.0 < cfg.views.fov_deg < 170.0, "views.fov_deg must be in (0, 170)"),
        (cfg.views.distance > 0.0, "views.distance must be positive"),
        (cfg.views.heldout_every >= 2, "views.heldout_every must be at least 2"),
        (1 <= cfg.views.supersample <= 8, "views.supersample must be in 1..8"),
        (all(r >= 16 for r in cfg.frames.resolution), "frames.resolution must be at least 16 x 16"),
        (0.0 < cfg.frames.fov_deg < 170.0, "frames.fov_deg must be in (0, 170)"),
        (0.0 < cfg.frames.distance[0] <= cfg.frames.distance[1], "frames.distance must be [near, far] with 0 < near <= far"),
        (cfg.frames.per_background >= 1, "frames.per_background must be at least 1"),
        (bool(cfg.frames.path) or len(cfg.frames.train_backgrounds) >= 1, "frames.train_backgrounds must not be empty"),
        (bool(cfg.frames.path) or len(cfg.frames.heldout_backgrounds) >= 1, "frames.heldout_backgrounds must not be empty"),
        (not set(cfg.frames.train_backgrounds) & set(cfg.frames.heldout_backgrounds),
         "frames: a background is both in train_backgrounds and heldout_backgrounds (held-out must be unseen)"),
        (cfg.train.max_seconds > 0 or cfg.train.steps > 0, "train: give max_seconds or steps"),
        (cfg.train.batch_rays >= 1, "train.batch_rays must be positive"),
        (cfg.train.n_samples >= 2, "train.n_samples must be at least 2"),
        (0 <= cfg.train.density_levels <= 8, "train.density_levels must be in 0..8 (0: all levels)"),
        (1 <= cfg.train.eval_supersample <= 8, "train.eval_supersample must be in 1..8"),
        (cfg.optimize.steps >= 1, "optimize.steps must be at least 1"),
        (cfg.optimize.lr > 0.0, "optimize.lr must be positive"),
        (cfg.optimize.lam >= 0.0, "optimize.lam must be >= 0"),
        (cfg.optimize.batch_frames >= 1, "optimize.batch_frames must be at least 1"),
        (cfg.optimize.rays_per_step >= 0, "optimize.rays_per_step must be >= 0"),
        (cfg.optimize.fp_weight >= 0.0, "optimize.fp_weight must be >= 0"),
        (cfg.optimize.crop_scale == 0.0 or cfg.optimize.crop_scale >= 1.0,
         "optimize.crop_scale must be 0 (off) or >= 1 (the crop holds the whole object)"),
        (0.0 <= cfg.frames.yaw_deg[0] <= cfg.frames.yaw_deg[1] <= cfg.frames.yaw_deg[0] + 360.0,
         "frames.yaw_deg must be [low, high] with low <= high <= low + 360"),
        (cfg.optimize.refine_object_pose_steps >= 1, "optimize.refine_object_pose_steps must be at least 1"),
        (cfg.crosscheck.spp >= 1, "crosscheck.spp must be at least 1"),
    ]
    for ok, msg in checks:
        if not ok:
            raise InputError(f"{where}: {msg}")


_SECTIONS = {f.name: f.type for f in fields(Config) if f.name != "source"}


def load_config(path: str | Path, overrides: dict[str, dict[str, Any]] | None = None) -> Config:
    """Read and validate a scene file; ``overrides`` maps section → {key: value} (e.g. from the CLI)."""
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
    where = source or "<config>"
    raw = {k: dict(v) if isinstance(v, dict) else v for k, v in raw.items()}
    for sec, kv in (overrides or {}).items():
        raw.setdefault(sec, {}).update(kv)
    unknown = sorted(set(raw) - set(_SECTIONS))
    if unknown:
        raise InputError(f"{where}: unknown table [{unknown[0]}] (known: {', '.join(_SECTIONS)})")
    hints = get_type_hints(Config)
    parts = {name: _section(hints[name], raw.get(name, {}), f"{where} [{name}]") for name in _SECTIONS}
    preset = parts["optimize"].preset
    if preset != "default":
        # A preset sets its values, but keys the user wrote explicitly in [optimize] still win.
        explicit = raw.get("optimize", {})
        parts["optimize"] = replace(parts["optimize"], **{k: v for k, v in PRESETS[preset].items() if k not in explicit})
    cfg = Config(**parts, source=str(Path(source).resolve()) if source else "")
    _validate(cfg, where)
    return cfg


def config_to_dict(cfg: Config) -> dict[str, dict[str, Any]]:
    """The resolved config as TOML-ready tables (enough to rerun the run)."""
    out: dict[str, dict[str, Any]] = {}
    for name in _SECTIONS:
        sec = dataclasses.asdict(getattr(cfg, name))
        out[name] = {k: list(v) if isinstance(v, tuple) else v for k, v in sec.items()}
    return out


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
