"""ONNX estimators with gradients: repair the graph, convert it to torch (onnx2torch), check parity.

onnxruntime gives no gradients, so an ONNX file is converted to a torch ``fx.GraphModule`` for the backward
pass. At load the converted module and onnxruntime are run on the same probe input (the card's
preprocessing applied to a seeded random image); the largest absolute output difference is kept as
``OnnxEstimator.parity``, and a conversion above the card's ``parity_tol`` (default 1e-3) is refused unless
``force=True``.

Real third-party graphs often use forms onnx2torch 1.5.15 cannot convert. :func:`repair_model` rewrites
them, with the onnx package, into equivalent ones it can:

* weights stored in ``Constant`` nodes → graph initializers;
* ``Identity`` nodes over initializers → removed (consumers read the initializer);
* ``auto_pad = SAME_UPPER / SAME_LOWER / VALID`` on Conv / MaxPool / AveragePool → explicit ``pads``
  (from the kernel, strides, dilations and, for strides > 1, the inferred input size);
* opset 18–20 graphs (torch's dynamo export is opset 18+; onnx2torch has no ``Resize``-18/19 converter) →
  opset 17: ``Resize`` keeps its opset-13 meaning when ``antialias = 0`` and ``axes`` is absent,
  ``Reduce*`` axes inputs become attributes, type-only op revisions are relabelled; anything else goes through
  ``onnx.version_converter``.

Where the card says ``[output] tap = true`` (the graph ends in its own Sigmoid or Softmax), :func:`tap_logits`
adds the tensor before that activation as an extra graph output (through any Reshape / Transpose / Squeeze /
Unsqueeze / Flatten / Identity that follow it), and the estimator reads it in place of the probabilities:
a model that is confidently wrong outputs probabilities of 1e-15 and less, whose logarithm no longer carries
a gradient, while its logits do. Parity is still checked on the graph's own outputs.

When a graph still cannot be converted, loading fails with a message naming the op and suggesting
``kind = "python"`` (a torch re-implementation) or ``gradient = "spsa"`` (black-box mode).
Export your own torch models with ``torch.onnx.export(..., opset_version=17, dynamo=False)``.
"""

from __future__ import annotations

import io
import math
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from codesign.adapters.base import Estimator, freeze
from codesign.adapters.card import EstimatorCard
from codesign.adapters.preprocessing import network_size, preprocess
from codesign.errors import InputError, MissingInputError

# onnx2torch 1.5.15's Slice converter indexes with a list, which torch deprecates with a UserWarning on every
# forward pass; the result is correct, and the warning would bury the CLI's own output.
warnings.filterwarnings("ignore", message="Using a non-tuple sequence for multidimensional indexing",
                        category=UserWarning, module=r"onnx2torch\.")

__all__ = [
    "OnnxEstimator",
    "load_onnx_estimator",
    "repair_model",
    "convert_onnx",
    "onnx_session",
    "run_session",
    "probe_input",
    "TARGET_OPSET",
    "tap_logits",
]

TARGET_OPSET = 17
"""The opset repaired graphs are brought to (the newest with every common op onnx2torch 1.5.15 converts)."""

# Ops whose revisions between opset 18 and 20 only add element types: relabelling them opset 17 is exact.
_TYPE_ONLY = {"Constant", "Identity", "Shape", "Size", "Cast", "CastLike", "Reshape", "Equal", "ConstantOfShape",
              "IsInf", "IsNaN"}
_REDUCE_AXES_ATTR = {"ReduceMean", "ReduceMax", "ReduceMin", "ReduceProd", "ReduceL1", "ReduceL2",
                     "ReduceLogSum", "ReduceLogSumExp", "ReduceSumSquare"}
_AUTO_PAD_OPS = {"Conv", "MaxPool", "AveragePool", "LpPool"}


def _onnx():
    try:
        import onnx
    except ImportError:  # pragma: no cover - onnx is a core dependency
        raise ImportError("ONNX estimators need the 'onnx' package (pip install codesign)") from None
    return onnx


def _attr(node, name: str, default: Any = None) -> Any:
    onnx = _onnx()
    for a in node.attribute:
        if a.name == name:
            return onnx.helper.get_attribute_value(a)
    return default


def _set_attr(node, name: str, value: Any) -> None:
    onnx = _onnx()
    _del_attr(node, name)
    node.attribute.append(onnx.helper.make_attribute(name, value))


def _del_attr(node, name: str) -> None:
    keep = [a for a in node.attribute if a.name != name]
    del node.attribute[:]
    node.attribute.extend(keep)


def _constants_to_initializers(model, notes: list[str]) -> None:
    onnx = _onnx()
    from onnx import numpy_helper

    g = model.graph
    keep = []
    n = 0
    for node in g.node:
        if node.op_type == "Constant" and node.domain in ("", "ai.onnx") and len(node.attribute) == 1:
            a = node.attribute[0]
            value = onnx.helper.get_attribute_value(a)
            if a.name == "value":
                arr = numpy_helper.to_array(value)
            elif a.name == "value_float":
                arr = np.array(value, dtype=np.float32)
            elif a.name == "value_floats":
                arr = np.array(list(value), dtype=np.float32)
            elif a.name == "value_int":
                arr = np.array(value, dtype=np.int64)
            elif a.name == "value_ints":
                arr = np.array(list(value), dtype=np.int64)
            else:  # sparse / string constants: leave them to the converter
                keep.append(node)
                continue
            g.initializer.append(numpy_helper.from_array(arr, name=node.output[0]))
            n += 1
            continue
        keep.append(node)
    if n:
        del g.node[:]
        g.node.extend(keep)
        notes.append(f"{n} Constant node(s) -> initializers")


def _remove_identity_over_initializers(model, notes: list[str]) -> None:
    g = model.graph
    inits = {t.name for t in g.initializer}
    outputs = {o.name for o in g.output}
    rename: dict[str, str] = {}
    keep = []
    for node in g.node:
        if node.op_type == "Identity" and node.input and node.input[0] in inits and node.output[0] not in outputs:
            rename[node.output[0]] = node.input[0]
            continue
        keep.append(node)
    if rename:
        for node in keep:
            for i, name in enumerate(node.input):
                while name in rename:
                    name = rename[name]
                node.input[i] = name
        del g.node[:]
        g.node.extend(keep)
        # value_info entries of removed values would dangle
        vi = [v for v in g.value_info if v.name not in rename]
        del g.value_info[:]
        g.value_info.extend(vi)
        notes.append(f"{len(rename)} Identity node(s) over initializers removed")


def _static_shapes(model) -> dict[str, list[int | None]]:
    onnx = _onnx()
    try:
        inferred = onnx.shape_inference.infer_shapes(model)
    except Exception:  # inference is a best effort; pads that need a shape then fail by name below
        inferred = model
    shapes: dict[str, list[int | None]] = {}
    for v in list(inferred.graph.value_info) + list(inferred.graph.input) + list(inferred.graph.output):
        t = v.type.tensor_type
        if t.HasField("shape"):
            shapes[v.name] = [d.dim_value if d.HasField("dim_value") else None for d in t.shape.dim]
    for t in inferred.graph.initializer:
        shapes[t.name] = list(t.dims)
    return shapes


def _explicit_pads(model, notes: list[str], source: str) -> None:
    g = model.graph
    todo = [n for n in g.node if n.op_type in _AUTO_PAD_OPS and _attr(n, "auto_pad", b"NOTSET") not in (b"NOTSET", "NOTSET")]
    if not todo:
        return
    shapes = _static_shapes(model)
    for node in todo:
        mode = _attr(node, "auto_pad")
        mode = mode.decode() if isinstance(mode, bytes) else mode
        kernel = _attr(node, "kernel_shape")
        if kernel is None and node.op_type == "Conv" and len(node.input) > 1 and node.input[1] in shapes:
            kernel = shapes[node.input[1]][2:]
        if kernel is None:
            raise InputError(f"onnx graph {source}: node {node.name or node.op_type!r} has auto_pad but no known kernel_shape")
        nd = len(kernel)
        strides = list(_attr(node, "strides", [1] * nd))
        dilations = list(_attr(node, "dilations", [1] * nd))
        if mode == "VALID":
            pads = [0] * (2 * nd)
        elif mode in ("SAME_UPPER", "SAME_LOWER"):
            begin, end = [], []
            for i in range(nd):
                span = (kernel[i] - 1) * dilations[i] + 1
                if strides[i] == 1:
                    total = span - 1
                else:
                    size = shapes.get(node.input[0], [None] * (nd + 2))
                    size = size[2 + i] if len(size) == nd + 2 else None
                    if not size:
                        raise InputError(
                            f"onnx graph {source}: node {node.name or node.op_type!r} auto_pad={mode} with stride "
                            f"{strides[i]} needs a static input size, which shape inference could not find"
                        )
                    out = math.ceil(size / strides[i])
                    total = max((out - 1) * strides[i] + span - size, 0)
                small, big = total // 2, total - total // 2
                if mode == "SAME_UPPER":
                    begin.append(small), end.append(big)
                else:
                    begin.append(big), end.append(small)
            pads = begin + end
        else:
            raise InputError(f"onnx graph {source}: node {node.name or node.op_type!r} has unknown auto_pad {mode!r}")
        _del_attr(node, "auto_pad")
        _set_attr(node, "pads", [int(p) for p in pads])
    notes.append(f"{len(todo)} auto_pad attribute(s) -> explicit pads")


def _lower_opset(model, notes: list[str], source: str):
    """Bring an opset 18-20 graph to opset 17 (see module docs); returns the (possibly new) model."""
    onnx = _onnx()
    from onnx import defs, numpy_helper

    version = next((o.version for o in model.opset_import if o.domain in ("", "ai.onnx")), None)
    if version is None or version <= TARGET_OPSET:
        return model
    inits = {t.name: t for t in model.graph.initializer}
    blockers: list[str] = []
    rewritten: dict[str, int] = {}
    plan = []
    for node in model.graph.node:
        if node.domain not in ("", "ai.onnx"):
            continue
        try:
            since = defs.get_schema(node.op_type, max_inclusive_version=version).since_version
        except Exception:
            blockers.append(node.op_type)
            continue
        if since <= TARGET_OPSET or node.op_type in _TYPE_ONLY:
            continue
        if node.op_type == "Resize":
            ok = int(_attr(node, "antialias", 0)) == 0 and _attr(node, "axes") is None
            ok = ok and _attr(node, "keep_aspect_ratio_policy", b"stretch") in (b"stretch", "stretch")
            ok = ok and _attr(node, "coordinate_transformation_mode", b"half_pixel") not in (b"half_pixel_symmetric", "half_pixel_symmetric")
            (plan.append(("resize", node)) if ok else blockers.append("Resize(antialias/axes/keep_aspect_ratio_policy)"))
        elif node.op_type in _REDUCE_AXES_ATTR:
            if len(node.input) < 2 or not node.input[1]:
                plan.append(("reduce", node))
            elif node.input[1] in inits:
                plan.append(("reduce", node))
            else:
                blockers.append(f"{node.op_type}(dynamic axes)")
        elif node.op_type == "AveragePool" and _attr(node, "dilations") is None:
            plan.append(("relabel", node))
        elif node.op_type == "Pad" and len([i for i in node.input if i]) <= 3 and _attr(node, "mode", b"constant") not in (b"wrap", "wrap"):
            plan.append(("relabel", node))
        else:
            blockers.append(node.op_type)
    if blockers:
        try:
            converted = onnx.version_converter.convert_version(model, TARGET_OPSET)
        except Exception as e:
            msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            raise InputError(
                f"onnx graph {source}: opset {version} op(s) {sorted(set(blockers))} cannot be brought to opset "
                f"{TARGET_OPSET} for conversion ({msg}); re-export with opset_version={TARGET_OPSET}, or use "
                f"kind = 'python' or gradient = 'spsa' (black-box mode) in the card"
            ) from None
        notes.append(f"opset {version} -> {TARGET_OPSET} by onnx.version_converter")
        return converted
    for what, node in plan:
        if what == "resize":
            for name in ("antialias", "axes", "keep_aspect_ratio_policy"):
                _del_attr(node, name)
        elif what == "reduce":
            if len(node.input) >= 2 and node.input[1]:
                axes = numpy_helper.to_array(inits[node.input[1]]).astype(np.int64).tolist()
                _set_attr(node, "axes", [int(a) for a in axes])
                del node.input[1:]
            elif int(_attr(node, "noop_with_empty_axes", 0)):
                blockers.append(f"{node.op_type}(noop_with_empty_axes)")
            _del_attr(node, "noop_with_empty_axes")
        rewritten[node.op_type] = rewritten.get(node.op_type, 0) + 1
    if blockers:
        raise InputError(f"onnx graph {source}: op(s) {sorted(set(blockers))} cannot be brought to opset {TARGET_OPSET}")
    for o in model.opset_import:
        if o.domain in ("", "ai.onnx"):
            o.version = TARGET_OPSET
    done = ", ".join(f"{k} x{v}" for k, v in sorted(rewritten.items()))
    notes.append(f"opset {version} -> {TARGET_OPSET}" + (f" (rewrote {done})" if done else ""))
    return model


_PASSTHROUGH = {"Reshape", "Transpose", "Squeeze", "Unsqueeze", "Flatten", "Identity"}
TAP_SUFFIX = "__codesign_logits"


def tap_logits(model, output: str, source: str = "<model>") -> str:
    """Add the pre-activation tensor of graph output ``output`` as an extra output (in place); returns its name.

    ``output`` must be produced by a Sigmoid or Softmax, possibly followed by shape-only ops, which are
    replayed on the logits. Raises a one-line ValueError naming the graph otherwise.
    """
    onnx = _onnx()
    producer = {o: n for n in model.graph.node for o in n.output}
    chain, name = [], output
    node = producer.get(name)
    while node is not None and node.op_type in _PASSTHROUGH:
        chain.append(node)
        node = producer.get(node.input[0])
    if node is None or node.op_type not in ("Sigmoid", "Softmax"):
        found = "a graph input or initializer" if node is None else f"a {node.op_type} node"
        raise InputError(f"onnx graph {source}: output.tap = true but output {output!r} comes from {found}, not a Sigmoid "
                         "or Softmax; set tap = false (the output already holds logits or probabilities)")
    current = node.input[0]
    for step in reversed(chain):
        new = onnx.NodeProto()
        new.CopyFrom(step)
        new.name = (step.name or step.op_type) + TAP_SUFFIX
        new.input[0] = current
        del new.output[:]
        new.output.append(step.output[0] + TAP_SUFFIX)
        model.graph.node.append(new)
        current = new.output[0]
    if current == node.input[0]:  # no chain: expose the activation's input through an Identity, under a fresh name
        ident = onnx.helper.make_node("Identity", [current], [output + TAP_SUFFIX], name=output + TAP_SUFFIX)
        model.graph.node.append(ident)
        current = ident.output[0]
    elem = next(o.type.tensor_type.elem_type for o in model.graph.output if o.name == output)
    model.graph.output.append(onnx.helper.make_tensor_value_info(current, elem, None))
    return current


def repair_model(model, source: str = "<model>"):
    """Rewrite a ModelProto into an equivalent one onnx2torch can convert; returns ``(model, notes)``.

    The input is not modified. ``notes`` lists each repair applied (empty for a clean graph).
    """
    onnx = _onnx()
    m = onnx.ModelProto()
    m.CopyFrom(model)
    notes: list[str] = []
    _constants_to_initializers(m, notes)
    _remove_identity_over_initializers(m, notes)
    _explicit_pads(m, notes, source)
    m = _lower_opset(m, notes, source)
    return m, notes


def convert_onnx(model, source: str = "<model>") -> torch.nn.Module:
    """onnx2torch conversion with a one-line error naming the op that could not be converted."""
    from onnx2torch import convert

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return convert(model)
    except (NotImplementedError, KeyError, ValueError, TypeError, AttributeError, RuntimeError) as e:
        text = str(e).strip().splitlines()[0] if str(e).strip() else ""
        msg = text if isinstance(e, NotImplementedError) else f"{type(e).__name__} {text}"
        raise InputError(
            f"onnx graph {source}: cannot convert to torch for gradients: {msg}; use kind = 'python' "
            f"(a torch re-implementation) or gradient = 'spsa' (black-box mode) in the card"
        ) from None


def onnx_session(model_bytes: bytes):
    """An onnxruntime CPU session for a serialised model."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.log_severity_level = 3
    return ort.InferenceSession(model_bytes, sess_options=opts, providers=["CPUExecutionProvider"])


def run_session(session, x: np.ndarray) -> list[np.ndarray]:
    """Run a single-input session; all outputs as float arrays, in graph order."""
    name = session.get_inputs()[0].name
    return [np.asarray(o) for o in session.run(None, {name: x.astype(np.float32, copy=False)})]


def probe_input(card: EstimatorCard, seed: int = 0) -> Tensor:
    """A seeded network-input tensor: the card's preprocessing of a random image (batch 1)."""
    spec = card.input
    if spec.size is not None:
        w, h = spec.size
    else:
        m = spec.multiple_of or 32
        h = w = m * max(1, math.ceil(64 / m))
    g = torch.Generator().manual_seed(seed)
    img = torch.rand(1, 3, h, w, generator=g)
    hw = network_size(spec, h, w)
    assert tuple(hw) == (h, w)
    return preprocess(img, spec)


def _graph_batch(model) -> int | None:
    t = model.graph.input[0].type.tensor_type
    if t.HasField("shape") and len(t.shape.dim) and t.shape.dim[0].HasField("dim_value"):
        return int(t.shape.dim[0].dim_value)
    return None


def _graph_input_dims(model) -> list[int | str | None]:
    """The declared dims of the graph's first input (symbolic names as strings, unknown as None)."""
    t = model.graph.input[0].type.tensor_type
    if not t.HasField("shape"):
        return []
    return [d.dim_value if d.HasField("dim_value") else (d.dim_param or None) for d in t.shape.dim]


def _graph_inputs(model) -> list[str]:
    inits = {t.name for t in model.graph.initializer}
    return [i.name for i in model.graph.input if i.name not in inits]


def load_onnx_model(card: EstimatorCard):
    """Load and sanity-check the card's ONNX file (FileNotFoundError / ValueError naming the card)."""
    onnx = _onnx()
    assert card.path is not None
    path = Path(card.path)
    if not path.is_file():
        raise MissingInputError(f"estimator card {card.label}: estimator.path: ONNX file not found at {path}")
    try:
        model = onnx.load(str(path))
    except Exception as e:
        raise InputError(f"estimator card {card.label}: estimator.path = {path.name}: not a readable ONNX file ({e})") from None
    if len(_graph_inputs(model)) != 1:
        raise InputError(
            f"estimator card {card.label}: ONNX graph has inputs {_graph_inputs(model)}; the adapter feeds exactly one image input"
        )
    return model


class OnnxEstimator(Estimator):
    """An ONNX model converted to torch (for gradients), checked against onnxruntime at load.

    Attributes:
        parity: max |onnxruntime − converted| over all outputs on the probe input.
        repairs: the graph repairs applied before conversion (see :func:`repair_model`).
        output_names: the graph's output names, for ``[output] name``.
    """

    def __init__(self, card: EstimatorCard, net: torch.nn.Module, output_names: list[str], parity: float,
                 repairs: list[str], fixed_batch: int | None, taps: dict[int, int] | None = None):
        super().__init__(card)
        self.net = freeze(net)
        self.output_names = tuple(output_names)
        self.parity = float(parity)
        self.repairs = list(repairs)
        self.fixed_batch = fixed_batch
        self.taps = dict(taps or {})
        """Graph output index → index of its tapped logits among the converted module's outputs."""
        self._freeze_all()

    def _run(self, x: Tensor) -> Any:
        if self.fixed_batch == 1 and x.shape[0] > 1:
            outs = [self.net(x[i : i + 1]) for i in range(x.shape[0])]
            if isinstance(outs[0], Tensor):
                return torch.cat(outs, 0)
            return tuple(torch.cat([o[k] for o in outs], 0) for k in range(len(outs[0])))
        return self.net(x)

    def run_network(self, x: Tensor) -> Any:
        out = self._run(x)
        if not self.taps:
            return out
        outs = list(out)
        graph = outs[: len(self.output_names)]
        for k, j in self.taps.items():
            graph[k] = outs[j]
        return graph[0] if len(graph) == 1 else tuple(graph)


def load_onnx_estimator(card: EstimatorCard, *, force: bool = False) -> OnnxEstimator:
    """Repair, convert and parity-check the card's ONNX model (see module docs)."""
    onnx = _onnx()
    model = load_onnx_model(card)
    repaired, notes = repair_model(model, card.label)
    names = [o.name for o in repaired.graph.output]
    taps: dict[int, int] = {}
    if card.output.tap:
        for ref in _tapped_outputs(card):
            k = _output_position(ref, names, card)
            tap_logits(repaired, names[k], card.label)
            taps[k] = len(repaired.graph.output) - 1
            notes.append(f"tapped the logits before the graph's own activation of output {names[k]!r}")
    net = convert_onnx(repaired, card.label)
    # onnxruntime runs the *original* file: parity also covers the repairs.
    buf = io.BytesIO()
    onnx.save(model, buf)
    session = onnx_session(buf.getvalue())
    x = probe_input(card)
    try:
        ref = run_session(session, x.numpy())
    except Exception as e:  # onnxruntime's InvalidArgument etc.: the card's input does not fit the graph
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise InputError(
            f"estimator card {card.label}: the ONNX graph rejects the card's input tensor of shape {tuple(x.shape)} "
            f"(graph input {_graph_input_dims(model)}); fix [input] size/layout in the card: {msg}"
        ) from None
    with torch.no_grad():
        out = net.eval()(x)
    outs = [out] if isinstance(out, Tensor) else list(out)
    outs = outs[: len(names)]  # tapped logits are extra outputs; parity is on the graph's own
    if len(outs) != len(ref):
        raise InputError(f"estimator card {card.label}: converted model has {len(outs)} outputs, onnxruntime {len(ref)}")
    parity = 0.0
    for o, r in zip(outs, ref):
        o = o.detach().cpu().numpy()
        if o.shape != r.shape:
            raise InputError(f"estimator card {card.label}: converted output shape {o.shape} != onnxruntime {r.shape}")
        if o.size:
            parity = max(parity, float(np.max(np.abs(o.astype(np.float64) - r.astype(np.float64)))))
    if not (parity <= card.parity_tol) and not force:
        raise InputError(
            f"estimator card {card.label}: converted model differs from onnxruntime by {parity:.3g} > "
            f"estimator.parity_tol = {card.parity_tol:g}; check the graph, raise the tolerance or load with force=True"
        )
    return OnnxEstimator(card, net, names, parity, notes, _graph_batch(model), taps)


def _tapped_outputs(card: EstimatorCard) -> list[int | str]:
    """The outputs whose logits ``tap = true`` reads: a detector's scores, else the task's output."""
    spec = card.output
    if spec.detection is not None:
        return [spec.detection.scores]
    return [spec.name if spec.name is not None else spec.index]


def _output_position(ref: int | str | None, names: list[str], card: EstimatorCard) -> int:
    if isinstance(ref, str):
        if ref not in names:
            raise InputError(f"estimator card {card.label}: output {ref!r} not among the graph's outputs {names}")
        return names.index(ref)
    assert ref is not None
    if ref >= len(names):
        raise InputError(f"estimator card {card.label}: output index {ref} but the graph has {len(names)} output(s)")
    return ref
