"""Estimator cards: a small TOML file next to a model that says how to feed it and read it.

A card describes everything the adapter owns, so the optimiser never knows about it: which file to load,
the network's input size, layout, value range, normalisation and channel order, and which output,
activation and channel (segmentation) or class (classification) is the task's target. Paths are relative
to the card's folder.

Example card::

    [estimator]
    kind = "onnx"            # "onnx" | "torch" | "torchscript" | "python"
    path = "model.onnx"      # torch: state-dict file + factory = "module:function"; python: entry = "module:factory"
    package = "rapidocr"     # optional: path is then inside this installed Python package (weights from PyPI)
    install = "pip install 'codesign[realmodels]'"   # optional: what brings the package, for the error message
    task = "segmentation"    # | "classification" | "detection"
    gradient = "autograd"    # | "spsa" | "nes" (black-box: onnxruntime + gradient estimates, onnx only)
    parity_tol = 1e-3        # onnx: refuse a conversion whose outputs differ more from onnxruntime

    [input]
    size = [128, 128]        # [W, H]; or multiple_of = 32 (the image is resized to the nearest multiple)
    layout = "NCHW"          # | "NHWC"
    range = [0.0, 1.0]       # the network's value range for sRGB 0..1
    mean = [0.0, 0.0, 0.0]   # subtracted after the range mapping (in range units) ...
    std = [1.0, 1.0, 1.0]    # ... then divided by
    channels = "RGB"         # | "BGR"
    crop = "none"            # | "object": the network reads a square crop around the object (crop_scale x its box)
    crop_scale = 1.5         # side of that crop over the longer side of the object's box

    [output]
    index = 0                # or name = "logits"
    activation = "sigmoid"   # "none" | "sigmoid" | "softmax"
    tap = false              # true: the graph ends in its own `activation`; read the tensor before it (logits)
    channel = 0              # target channel (segmentation) / target class (classification, detection)
    layout = "NCHW"          # | "NHWC" for (B, h, w, C) segmentation outputs
    regions = "none"         # | "db": score a text detector's map as boxes (DB's post-process; see RegionSpec)
    region_threshold = 0.3   # db: binarise the map here ...
    box_threshold = 0.5      # ... keep a region whose mean probability reaches this ...
    unclip = 1.6             # ... and grow its box by area x unclip / perimeter (DB's unclip ratio)

    [output]                 # detection: two outputs, boxes and scores, each by index or name
    boxes = 0                # (B, N, 4) boxes, or name = "boxes"
    scores = 1               # (B, N, C) per-class scores or (B, N) target scores
    box_format = "xyxy"      # | "xywh" | "cxcywh"
    box_units = "pixels"     # of the network input | "normalized" (0..1 of its width / height)
    activation = "sigmoid"   # of the scores: "sigmoid" | "softmax" (over C) | "none" (probabilities)
    channel = 0              # target class
    threshold = 0.5          # a box counts as a detection at score >= threshold
    decoded = true           # the model exports decoded boxes (no anchor decoding happens here; NMS is not needed)

    [blackbox]               # only read when gradient = "spsa" | "nes"
    queries = 200            # network evaluations per backward pass (antithetic pairs = queries / 2)
    sigma = 1e-2             # finite-difference step, in network-input units
    seed = 0
    downsample = 4           # probe directions at 1/downsample resolution, upsampled bilinearly

    [notes]                  # free-form strings for people (how the model was made, caveats)
    how = "..."

Errors name the card file and the key, on one line.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, get_args

from codesign.errors import InputError, MissingInputError

__all__ = [
    "Kind",
    "Task",
    "Layout",
    "Activation",
    "GradientMode",
    "InputSpec",
    "OutputSpec",
    "BlackBoxSpec",
    "BoxFormat",
    "BoxUnits",
    "DetectionSpec",
    "RegionSpec",
    "EstimatorCard",
    "load_card",
    "parse_card",
]

Kind = Literal["onnx", "torch", "torchscript", "python"]
Task = Literal["segmentation", "classification", "detection"]
BoxFormat = Literal["xyxy", "xywh", "cxcywh"]
BoxUnits = Literal["pixels", "normalized"]
Layout = Literal["NCHW", "NHWC"]
Activation = Literal["none", "sigmoid", "softmax"]
GradientMode = Literal["autograd", "spsa", "nes"]
Channels = Literal["RGB", "BGR"]


@dataclass(frozen=True)
class InputSpec:
    """How an sRGB image in [0, 1] becomes the network's input tensor."""

    size: tuple[int, int] | None = None
    """Fixed network input size [W, H]; None when ``multiple_of`` is used."""
    multiple_of: int | None = None
    """Resize each side to the nearest positive multiple of this (fully convolutional nets)."""
    layout: Layout = "NCHW"
    range: tuple[float, float] = (0.0, 1.0)
    """Values that sRGB 0 and 1 map to (e.g. [0, 255])."""
    mean: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Subtracted per channel after the range mapping, in the network's channel order."""
    std: tuple[float, float, float] = (1.0, 1.0, 1.0)
    channels: Channels = "RGB"
    crop: Literal["none", "object"] = "none"
    """``object``: the network reads a square crop around the object (as unadversarial examples feed classifiers),
    resized to ``size`` (or kept at the frame's scale, rounded to ``multiple_of``); outputs are mapped back to the
    frame. Callers give the object's box (:meth:`Estimator.predict`'s ``boxes``)."""
    crop_scale: float = 1.5
    """Side of the crop over the longer side of the object's box (context around it)."""


@dataclass(frozen=True)
class DetectionSpec:
    """A detector's two outputs (each by index or name) and how to read them."""

    boxes: int | str = 0
    """Output holding (B, N, 4) boxes: an index into the outputs or an output name."""
    scores: int | str = 1
    """Output holding (B, N, C) per-class scores or (B, N) target-class scores."""
    box_format: BoxFormat = "xyxy"
    box_units: BoxUnits = "pixels"
    """``pixels`` of the network input, or ``normalized`` (0..1 of the input's width and height)."""
    threshold: float = 0.5
    """A box is a detection at target-class score >= threshold."""


@dataclass(frozen=True)
class RegionSpec:
    """How a segmentation map becomes boxes for scoring (``[output] regions = "db"``): DB's post-process.

    Text detectors of the DB family (PaddleOCR's) mark a shrunk kernel of each text line; their own
    post-process binarises the map at ``region_threshold``, keeps connected regions whose mean probability is
    at least ``box_threshold`` and grows each region's box by ``area × unclip / perimeter``. Success is then
    box-level, as text detection is scored: every connected part of the frame's target (each word) is matched
    by a region box with IoU ≥ 0.5.
    """

    region_threshold: float = 0.3
    box_threshold: float = 0.5
    unclip: float = 1.6


@dataclass(frozen=True)
class OutputSpec:
    """Which network output is the task's, and how it becomes probabilities."""

    index: int | None = 0
    name: str | None = None
    activation: Activation = "sigmoid"
    channel: int = 0
    layout: Layout = "NCHW"
    tap: bool = False
    """The graph ends in its own ``activation``: the adapter reads the tensor before it (the logits), so task
    losses keep a gradient where the model is confidently wrong (ONNX cards only)."""
    detection: DetectionSpec | None = None
    """Detection cards: boxes / scores outputs (None for the other tasks)."""
    regions: RegionSpec | None = None
    """Segmentation cards scored as boxes of regions (``regions = "db"``); None: scored by mask IoU."""


@dataclass(frozen=True)
class BlackBoxSpec:
    """Gradient-estimate settings for black-box mode (see :mod:`codesign.adapters.blackbox`)."""

    queries: int = 200
    sigma: float = 1e-2
    seed: int = 0
    downsample: int = 4


@dataclass(frozen=True)
class EstimatorCard:
    """A parsed, validated card. ``source`` is the card file; model paths are resolved absolute."""

    source: Path
    kind: Kind
    task: Task
    path: Path | None = None
    factory: str | None = None
    entry: str | None = None
    gradient: GradientMode = "autograd"
    parity_tol: float = 1e-3
    name: str = ""
    input: InputSpec = field(default_factory=InputSpec)
    output: OutputSpec = field(default_factory=OutputSpec)
    blackbox: BlackBoxSpec = field(default_factory=BlackBoxSpec)
    notes: dict[str, Any] = field(default_factory=dict)

    @property
    def label(self) -> str:
        """Short identifier used in error messages: the card file."""
        return str(self.source)


_SECTIONS = {"estimator", "input", "output", "blackbox", "notes"}
_ESTIMATOR_KEYS = {"kind", "path", "package", "install", "factory", "entry", "task", "gradient", "parity_tol", "name"}
_INPUT_KEYS = {"size", "multiple_of", "layout", "range", "mean", "std", "channels", "crop", "crop_scale"}
_OUTPUT_KEYS = {"index", "name", "activation", "channel", "layout", "tap", "regions", "region_threshold",
                "box_threshold", "unclip"}
_DETECTION_KEYS = {"boxes", "scores", "box_format", "box_units", "activation", "channel", "threshold", "decoded", "tap"}
_BLACKBOX_KEYS = {"queries", "sigma", "seed", "downsample"}


class _Reader:
    """Typed access to one card table, with errors that name the card and the key."""

    def __init__(self, card: str, section: str, table: Any, allowed: set[str]):
        if not isinstance(table, dict):
            raise InputError(f"estimator card {card}: [{section}] must be a table")
        unknown = sorted(set(table) - allowed)
        if unknown:
            raise InputError(
                f"estimator card {card}: unknown key {section}.{unknown[0]} (allowed: {', '.join(sorted(allowed))})"
            )
        self.card, self.section, self.table = card, section, table

    def _err(self, key: str, what: str) -> InputError:
        return InputError(f"estimator card {self.card}: {self.section}.{key} {what}, got {self.table.get(key)!r}")

    def has(self, key: str) -> bool:
        return key in self.table

    def choice(self, key: str, options: tuple[str, ...], default: str | None = None) -> str:
        if key not in self.table:
            if default is None:
                raise InputError(f"estimator card {self.card}: missing key {self.section}.{key} (one of {options})")
            return default
        v = self.table[key]
        if v not in options:
            raise self._err(key, f"must be one of {options}")
        return v

    def boolean(self, key: str, default: bool) -> bool:
        if key not in self.table:
            return default
        v = self.table[key]
        if not isinstance(v, bool):
            raise self._err(key, "must be true or false")
        return v

    def index_or_name(self, key: str) -> int | str:
        if key not in self.table:
            raise InputError(f"estimator card {self.card}: missing key {self.section}.{key} (an output index or name)")
        v = self.table[key]
        if isinstance(v, bool) or not isinstance(v, (int, str)) or (isinstance(v, int) and v < 0) or v == "":
            raise self._err(key, "must be an output index >= 0 or an output name")
        return v

    def string(self, key: str) -> str | None:
        if key not in self.table:
            return None
        v = self.table[key]
        if not isinstance(v, str) or not v:
            raise self._err(key, "must be a non-empty string")
        return v

    def integer(self, key: str, default: int | None, minimum: int) -> int | None:
        if key not in self.table:
            return default
        v = self.table[key]
        if isinstance(v, bool) or not isinstance(v, int) or v < minimum:
            raise self._err(key, f"must be an integer >= {minimum}")
        return v

    def number(self, key: str, default: float, positive: bool = True) -> float:
        if key not in self.table:
            return default
        v = self.table[key]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or (positive and v <= 0):
            raise self._err(key, "must be a finite number" + (" > 0" if positive else ""))
        return float(v)

    def numbers(self, key: str, n: int, default: tuple | None, positive: bool = False) -> tuple | None:
        if key not in self.table:
            return default
        v = self.table[key]
        ok = (
            isinstance(v, list)
            and len(v) == n
            and all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v)
        )
        if ok and positive:
            ok = all(x > 0 for x in v)
        if not ok:
            raise self._err(key, f"must be a list of {n} finite numbers" + (" > 0" if positive else ""))
        return tuple(float(x) for x in v)


def parse_card(data: dict[str, Any], source: str | Path) -> EstimatorCard:
    """Validate a card already parsed from TOML. ``source`` is the card's path (relative paths resolve from it)."""
    source = Path(source)
    card = str(source)
    unknown = sorted(set(data) - _SECTIONS)
    if unknown:
        raise InputError(f"estimator card {card}: unknown table [{unknown[0]}] (allowed: {', '.join(sorted(_SECTIONS))})")
    if "estimator" not in data:
        raise InputError(f"estimator card {card}: missing table [estimator]")
    est = _Reader(card, "estimator", data["estimator"], _ESTIMATOR_KEYS)
    kind = est.choice("kind", get_args(Kind))
    task = est.choice("task", get_args(Task))
    gradient = est.choice("gradient", get_args(GradientMode), "autograd")
    if gradient != "autograd" and kind != "onnx":
        raise InputError(f"estimator card {card}: estimator.gradient = {gradient!r} (black-box) needs kind = 'onnx'")

    package = est.string("package")
    install = est.string("install")
    root = source.parent if package is None else _package_folder(package, install, card)

    def resolve(key: str) -> Path:
        rel = est.string(key)
        if rel is None:
            raise InputError(f"estimator card {card}: missing key estimator.{key} (needed for kind = {kind!r})")
        p = (root / rel).resolve()
        if not p.is_file():
            where = f" in the installed package {package!r}" if package else ""
            raise MissingInputError(f"estimator card {card}: estimator.{key} = {rel!r}: file not found{where} at {p}")
        return p

    path = factory = entry = None
    if kind in ("onnx", "torchscript"):
        path = resolve("path")
    elif kind == "torch":
        factory = est.string("factory")
        if factory is None or ":" not in factory:
            raise InputError(f"estimator card {card}: estimator.factory must be 'module:function' for kind = 'torch'")
        path = resolve("path") if est.has("path") else None
    elif kind == "python":
        entry = est.string("entry")
        if entry is None or ":" not in entry:
            raise InputError(f"estimator card {card}: estimator.entry must be 'module:factory' for kind = 'python'")
        path = resolve("path") if est.has("path") else None
    for key, allowed_kinds in (("factory", ("torch",)), ("entry", ("python",))):
        if est.has(key) and kind not in allowed_kinds:
            raise InputError(f"estimator card {card}: estimator.{key} is not used by kind = {kind!r}")

    inp = _Reader(card, "input", data.get("input", {}), _INPUT_KEYS)
    size = inp.numbers("size", 2, None, positive=True)
    if size is not None and any(s != int(s) for s in size):
        raise InputError(f"estimator card {card}: input.size must be two positive integers [W, H], got {list(size)}")
    multiple_of = inp.integer("multiple_of", None, 1)
    if (size is None) == (multiple_of is None):
        raise InputError(f"estimator card {card}: [input] needs exactly one of size = [W, H] or multiple_of = N")
    rng = inp.numbers("range", 2, (0.0, 1.0))
    if rng[0] == rng[1]:
        raise InputError(f"estimator card {card}: input.range must map 0 and 1 to different values, got {list(rng)}")
    input_spec = InputSpec(
        size=None if size is None else (int(size[0]), int(size[1])),
        multiple_of=multiple_of,
        layout=inp.choice("layout", get_args(Layout), "NCHW"),
        range=rng,
        mean=inp.numbers("mean", 3, (0.0, 0.0, 0.0)),
        std=inp.numbers("std", 3, (1.0, 1.0, 1.0), positive=True),
        channels=inp.choice("channels", get_args(Channels), "RGB"),
        crop=inp.choice("crop", ("none", "object"), "none"),
        crop_scale=inp.number("crop_scale", 1.5),
    )
    if input_spec.crop_scale < 1.0:
        raise InputError(f"estimator card {card}: input.crop_scale must be >= 1 (the crop holds the whole object), "
                         f"got {input_spec.crop_scale}")

    if task == "detection":
        output_spec = _detection_output(card, data.get("output", {}))
    else:
        out = _Reader(card, "output", data.get("output", {}), _OUTPUT_KEYS)
        if out.has("index") and out.has("name"):
            raise InputError(f"estimator card {card}: [output] takes index or name, not both")
        name = out.string("name")
        output_spec = OutputSpec(
            index=None if name is not None else out.integer("index", 0, 0),
            name=name,
            activation=out.choice("activation", get_args(Activation), "sigmoid" if task == "segmentation" else "softmax"),
            channel=out.integer("channel", 0, 0),
            layout=out.choice("layout", get_args(Layout), "NCHW"),
            tap=out.boolean("tap", False),
            regions=_regions(card, out, task),
        )
    if output_spec.tap and kind != "onnx":
        raise InputError(f"estimator card {card}: output.tap = true needs kind = 'onnx' (a torch model should return its logits)")
    if output_spec.tap and output_spec.activation == "none":
        raise InputError(f"estimator card {card}: output.tap = true needs the activation the graph ends in (sigmoid or softmax)")

    bb = _Reader(card, "blackbox", data.get("blackbox", {}), _BLACKBOX_KEYS)
    queries = bb.integer("queries", 200, 2)
    if queries % 2:
        raise InputError(f"estimator card {card}: blackbox.queries must be even (antithetic pairs), got {queries}")
    blackbox = BlackBoxSpec(
        queries=queries,
        sigma=bb.number("sigma", 1e-2),
        seed=bb.integer("seed", 0, 0),
        downsample=bb.integer("downsample", 4, 1),
    )

    notes = data.get("notes", {})
    if not isinstance(notes, dict):
        raise InputError(f"estimator card {card}: [notes] must be a table")
    return EstimatorCard(
        source=source,
        kind=kind,
        task=task,
        path=path,
        factory=factory,
        entry=entry,
        gradient=gradient,
        parity_tol=est.number("parity_tol", 1e-3),
        name=est.string("name") or source.parent.name,
        input=input_spec,
        output=output_spec,
        blackbox=blackbox,
        notes=dict(notes),
    )


def _package_folder(package: str, install: str | None, card: str) -> Path:
    """The folder of an installed Python package, found without importing it."""
    import importlib.util

    try:
        spec = importlib.util.find_spec(package)
    except (ImportError, ValueError):
        spec = None
    if spec is None or not spec.submodule_search_locations:
        how = install or f"pip install {package}"
        raise InputError(f"estimator card {card}: estimator.package = {package!r} is not installed; {how} brings it")
    return Path(list(spec.submodule_search_locations)[0])


def _regions(card: str, out: "_Reader", task: str) -> RegionSpec | None:
    kind = out.choice("regions", ("none", "db"), "none")
    extra = [k for k in ("region_threshold", "box_threshold", "unclip") if out.has(k)]
    if kind == "none":
        if extra:
            raise InputError(f"estimator card {card}: output.{extra[0]} is only read with output.regions = 'db'")
        return None
    if task != "segmentation":
        raise InputError(f"estimator card {card}: output.regions = 'db' scores a segmentation map; task is {task!r}")
    spec = RegionSpec(region_threshold=out.number("region_threshold", 0.3), box_threshold=out.number("box_threshold", 0.5),
                      unclip=out.number("unclip", 1.6, positive=False))
    if spec.unclip < 0:
        raise InputError(f"estimator card {card}: output.unclip must be >= 0 (0: compare the kernels), got {spec.unclip}")
    for k in ("region_threshold", "box_threshold"):
        if not 0.0 < getattr(spec, k) < 1.0:
            raise InputError(f"estimator card {card}: output.{k} must lie in (0, 1), got {getattr(spec, k)}")
    return spec


def _detection_output(card: str, table: Any) -> OutputSpec:
    """``[output]`` of a detection card (see the module docs)."""
    out = _Reader(card, "output", table, _DETECTION_KEYS)
    for key in ("boxes", "scores"):
        if not out.has(key):
            raise InputError(f"estimator card {card}: a detection card needs output.{key} (the index or name of its "
                             f"{'(B, N, 4) boxes' if key == 'boxes' else '(B, N, C) or (B, N) scores'} output)")
    boxes, scores = out.index_or_name("boxes"), out.index_or_name("scores")
    if boxes == scores:
        raise InputError(f"estimator card {card}: output.boxes and output.scores name the same output {boxes!r}")
    if not out.boolean("decoded", True):
        raise InputError(f"estimator card {card}: output.decoded = false: codesign reads decoded boxes only; export the "
                         "model with its box decoding (anchors / grid offsets applied) and set decoded = true")
    threshold = out.number("threshold", 0.5)
    if not 0.0 < threshold < 1.0:
        raise InputError(f"estimator card {card}: output.threshold must lie in (0, 1), got {threshold}")
    return OutputSpec(
        index=None,
        activation=out.choice("activation", get_args(Activation), "sigmoid"),
        channel=out.integer("channel", 0, 0),
        tap=out.boolean("tap", False),
        detection=DetectionSpec(
            boxes=boxes,
            scores=scores,
            box_format=out.choice("box_format", get_args(BoxFormat), "xyxy"),
            box_units=out.choice("box_units", get_args(BoxUnits), "pixels"),
            threshold=threshold,
        ),
    )


def load_card(path: str | Path) -> EstimatorCard:
    """Read and validate a card file; raises FileNotFoundError / ValueError naming the card and the key."""
    path = Path(path)
    if not path.is_file():
        raise MissingInputError(f"estimator card not found: {path}")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise InputError(f"estimator card {path}: not valid TOML ({e})") from None
    return parse_card(data, path.resolve())
