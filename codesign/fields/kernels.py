"""How the grid field runs its tiny MLPs, and the choice between the ways by measurement on this machine.

The grid field's MLPs are 64 wide. Their GEMMs run near the CPU's peak, but in eager PyTorch every
``(N, 64)`` activation also goes through memory several more times, for the bias, the ReLU, the saved
activations, the ReLU's gradient, the bias gradients and the ``cat`` of the inputs. Two levers act on that,
and whether each pays depends on the CPU:

* ``precision="bfloat16"``: the GEMMs in bfloat16, with float32 accumulation. On CPUs with bf16 units
  (AVX512-BF16, AMX) they are 3-5x faster. On an AVX2-only CPU, a bf16 MLP ran ten times *slower* than
  float32.
* ``kernel="compiled"``: ``torch.compile`` (inductor's CPU backend) of each MLP head, forward and backward.
  It fuses the element-wise work, the casts and the colour head's SH encoding and ``cat`` into a few loops
  around the GEMMs. The first compile on a machine takes ~30-40 s (inductor caches it on disk, later
  processes load it in seconds).
* ``kernel="fused"`` (float32, CPU): the C++ kernel of ``csrc/mlp.cpp``, built for this CPU
  (``-march=native``). It runs each head's layers, forward and backward, over chunks of 128 rows whose
  activations stay in cache, with bias, ReLU (and its backward mask) and the colour head's sigmoid applied as
  each output tile is stored, the colour head's input (its parts, the SH of the directions) assembled per
  chunk, and the weight gradients summed per thread; the backward pass runs each chunk's forward again
  rather than keeping activations. One GEMM per layer over the whole batch, as eager PyTorch runs it, sends
  every ``(N, 64)`` activation through memory several times instead. Where the kernel cannot be built it is
  not a candidate.

:func:`choose_mlp_kernel` times each candidate that this machine can run on the field's own MLP heads (forward
and backward of density and colour, round-robin so load changes hit all alike). It checks each candidate's
values and gradients against eager float32, keeps the fastest that agrees, and caches the choice per machine
and field shape. Eager float32 stays the reference and the fallback. Compiled kernels run only while the field
trains (``field.training``); evaluation and rendering stay eager, so inference never waits for a compile.
"""

from __future__ import annotations

import hashlib
import json
import os
import statistics
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field as dc_field
from pathlib import Path
from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.autograd.function import once_differentiable

from codesign.errors import first_line
from codesign.fields.encoding import real_sh

__all__ = ["MlpKernel", "MlpPrecision", "KernelChoice", "mlp_head", "colour_head", "choose_mlp_kernel",
           "fused_available", "has_bf16_units", "kernel_cache_path", "warm_up", "kernel_candidates"]

MlpKernel = Literal["eager", "compiled", "fused"]
MlpPrecision = Literal["float32", "bfloat16"]
KERNELS: tuple[str, ...] = ("eager", "compiled", "fused")
PRECISIONS: tuple[str, ...] = ("float32", "bfloat16")

MIN_GAIN = 1.05
"""A candidate replaces eager float32 only when it measures at least this much faster (timing noise)."""


def _layers(net: nn.Sequential) -> tuple[tuple[Tensor, Tensor], ...]:
    return tuple((m.weight, m.bias) for m in net if isinstance(m, nn.Linear))


def _mlp_math(x: Tensor, layers: tuple[tuple[Tensor, Tensor], ...], bf16: bool) -> Tensor:
    """Linear/ReLU/.../Linear on ``x``; with ``bf16`` the GEMMs take bfloat16 operands (as autocast runs them)."""
    dt = torch.bfloat16 if bf16 else x.dtype
    h = x.to(dt)
    for i, (w, b) in enumerate(layers):
        h = F.linear(h, w.to(dt), b.to(dt))
        if i < len(layers) - 1:
            h = torch.relu(h)
    return h.to(x.dtype)


def _colour_math(parts: list[Tensor], d: Tensor, layers: tuple[tuple[Tensor, Tensor], ...], bf16: bool,
                 sh_degree: int) -> Tensor:
    inp = torch.cat([*parts, real_sh(d, sh_degree).to(parts[0].dtype)], dim=-1)
    return torch.sigmoid(_mlp_math(inp, layers, bf16))


class _FusedMlp(torch.autograd.Function):
    """The C++ fused MLP (``csrc/mlp.cpp``): ``(spec, *parts, d, w_1, b_1, ..., w_L, b_L) -> MLP(cat(*parts,
    SH(d)))`` as the column blocks ``spec`` names (through a sigmoid when it says so). It keeps no activations:
    the backward pass runs the forward pass again, chunk by chunk, in cache."""

    @staticmethod
    def forward(ctx, spec, *tensors):  # noqa: D401
        from codesign.extensions import load_mlp_ext

        n_parts, sh_degree, sigmoid, blocks = spec
        ctx.spec = spec
        ctx.save_for_backward(*tensors)
        parts, d, params = tensors[:n_parts], tensors[n_parts], tensors[n_parts + 1:]
        return tuple(load_mlp_ext().mlp_forward(list(parts), d, _sh_constants(), sh_degree, list(params[0::2]),
                                                list(params[1::2]), sigmoid, list(blocks)))

    @staticmethod
    @once_differentiable
    def backward(ctx, *grad_blocks):
        from codesign.extensions import load_mlp_ext

        n_parts, sh_degree, sigmoid, _ = ctx.spec
        tensors = ctx.saved_tensors
        parts, d, params = tensors[:n_parts], tensors[n_parts], tensors[n_parts + 1:]
        need = ctx.needs_input_grad[1:]
        grads = load_mlp_ext().mlp_backward([_unit_columns(g) for g in grad_blocks], list(parts), d, _sh_constants(),
                                            sh_degree, list(params[0::2]), list(params[1::2]), sigmoid,
                                            [bool(x) for x in need[:n_parts]])
        g_parts, g_params = grads[:n_parts], grads[n_parts:]
        return (None, *(g if nd else None for g, nd in zip(g_parts, need[:n_parts])), None,
                *(g if nd else None for g, nd in zip(g_params, need[n_parts + 1:])))


def _unit_columns(t: Tensor) -> Tensor:
    """``t`` (N, k) as the kernel reads it: any row stride, unit column stride (``h[:, 1:]`` passes as it is)."""
    return t if t.dtype == torch.float32 and (t.shape[1] <= 1 or t.stride(1) == 1) else t.float().contiguous()


_SH: list[Tensor] = []


def _sh_constants() -> Tensor:
    """The real-SH constants of :func:`codesign.fields.encoding.real_sh`, for the C++ kernel (one source)."""
    if not _SH:
        from codesign.fields.encoding import real_sh_constants

        _SH.append(torch.tensor(real_sh_constants(), dtype=torch.float32))
    return _SH[0]


def fused_available() -> bool:
    """Whether the C++ fused MLP kernel is built (or can be built) on this machine."""
    from codesign.extensions import load_mlp_ext

    return load_mlp_ext() is not None


def _use_fused(kernel: str, x: Tensor) -> bool:
    return kernel == "fused" and x.dtype == torch.float32 and x.device.type == "cpu" and fused_available()


def _fused(net: nn.Sequential, parts: Sequence[Tensor], d: Tensor | None = None, sh_degree: int = 0,
           sigmoid: bool = False, blocks: Sequence[int] = ()) -> tuple[Tensor, ...]:
    """``net(cat(*parts, SH(d)))`` (sigmoid applied when asked) by the C++ kernel, as the column blocks of widths
    ``blocks`` (default: one); ``parts`` may be column views."""
    parts = [_unit_columns(p) for p in parts]
    if d is None:
        d, sh_degree = parts[0].new_empty(0), 0
    params = [p for wb in _layers(net) for p in wb]
    return _FusedMlp.apply((len(parts), sh_degree, sigmoid, tuple(blocks)), *parts, d.contiguous(), *params)


_compiled: dict[str, Callable] = {}


def _compiled_fn(name: str) -> Callable:
    if name not in _compiled:
        fn = {"mlp": _mlp_math, "colour": _colour_math}[name]
        _compiled[name] = torch.compile(fn, dynamic=False)
    return _compiled[name]


def _use_compiled(kernel: str, x: Tensor, training: bool) -> bool:
    # Training steps only: no-grad passes (occupancy updates, previews) would each need a graph of their own.
    return (kernel == "compiled" and training and torch.is_grad_enabled() and x.dtype == torch.float32
            and x.shape[0] >= 2)


def padded_rows(n: int, per_octave: int = 8, smallest: int = 128) -> int:
    """``n`` rounded up to one of ``per_octave`` sizes per power of two (at most 12.5 % more rows for 8).

    bfloat16 GEMMs on a CPU run through oneDNN, which builds (JIT-compiles) a kernel for each new shape and
    caches it. A renderer's batches change size every call (occupancy culling, colour thresholds), so every
    call built a kernel: ~0.85 ms per 64-wide GEMM, more than the GEMM itself (0.16 ms at 8192 rows on a 2-core
    Xeon). Padding the rows to a few sizes lets the cache hold them all.
    """
    if n <= smallest:
        return smallest
    step = 1 << max((n - 1).bit_length() - 1 - (per_octave.bit_length() - 1), 0)
    return -(-n // step) * step


def _pad_rows(ts: Sequence[Tensor], rows: int) -> list[Tensor]:
    return [t if t.shape[0] == rows else F.pad(t, (0, 0, 0, rows - t.shape[0])) for t in ts]


def mlp_head(net: nn.Sequential, x: Tensor, *, kernel: str, precision: str, training: bool,
             blocks: Sequence[int] | None = None) -> Tensor | list[Tensor]:
    """``net(x)`` (float32 out) by the chosen kernel and precision (float64 inputs: always eager float64).

    ``blocks``: return the output as a list of column blocks of these widths (the fused kernel writes them as
    separate tensors, so their gradients need no slicing back into one).
    """
    if _use_fused(kernel, x):
        out = _fused(net, [x], blocks=blocks or ())
        return list(out) if blocks else out[0]
    out = _mlp_head(net, x, kernel=kernel, precision=precision, training=training)
    return list(out.split(list(blocks), dim=1)) if blocks else out


def _mlp_head(net: nn.Sequential, x: Tensor, *, kernel: str, precision: str, training: bool) -> Tensor:
    bf16 = precision == "bfloat16" and x.dtype == torch.float32
    n = x.shape[0]
    if bf16 and n > 0:  # padded rows are computed and dropped: no gradient reaches the weights through them
        (x,) = _pad_rows([x], padded_rows(n))
    if _use_compiled(kernel, x, training):
        torch._dynamo.mark_dynamic(x, 0)
        return _compiled_fn("mlp")(x, _layers(net), bf16)[:n]
    with torch.autocast(device_type=x.device.type, dtype=torch.bfloat16, enabled=bf16):
        out = net(x)
    return out.to(x.dtype)[:n]


def colour_head(net: nn.Sequential, parts: list[Tensor], d: Tensor, sh_degree: int, *, kernel: str, precision: str,
                training: bool) -> Tensor:
    """``sigmoid(net(cat(*parts, SH(d))))`` in (0, 1) by the chosen kernel and precision (``parts``: (N, k_i))."""
    ref = parts[0]
    if _use_fused(kernel, ref) and 1 <= sh_degree <= 4 and d.dtype == ref.dtype and not d.requires_grad:
        return _fused(net, parts, d, sh_degree, sigmoid=True)[0]
    bf16 = precision == "bfloat16" and ref.dtype == torch.float32
    n = ref.shape[0]
    if bf16 and n > 0:
        *parts, d = _pad_rows([*parts, d], padded_rows(n))  # zero directions: SH of an eps-guarded zero, finite
    if _use_compiled(kernel, parts[0], training):
        for t in (*parts, d):
            torch._dynamo.mark_dynamic(t, 0)
        return _compiled_fn("colour")(list(parts), d, _layers(net), bf16, sh_degree)[:n]
    inp = torch.cat([*parts, real_sh(d, sh_degree).to(ref.dtype)], dim=-1)
    with torch.autocast(device_type=ref.device.type, dtype=torch.bfloat16, enabled=bf16):
        out = net(inp)
    return torch.sigmoid(out.to(ref.dtype))[:n]


def has_bf16_units() -> bool:
    """Whether this CPU reports bfloat16 arithmetic units (AVX512-BF16 or AMX-BF16 in /proc/cpuinfo)."""
    from codesign.bench import cpu_flags

    flags = set(cpu_flags())
    return "avx512_bf16" in flags or "amx_bf16" in flags


def kernel_cache_path() -> Path:
    """Where choices are cached: ``$CODESIGN_CACHE_DIR``, else ``$XDG_CACHE_HOME/codesign``, else ``~/.cache/codesign``."""
    root = os.environ.get("CODESIGN_CACHE_DIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "codesign")
    return Path(root) / "mlp_kernels.json"


@dataclass(frozen=True)
class KernelChoice:
    """The MLP kernel a field trains with, and why."""

    kernel: str
    precision: str
    reason: str
    ms: dict[str, float] = dc_field(default_factory=dict)
    """Median forward+backward milliseconds per candidate (``"kernel/precision"``) per ``n`` samples, measured
    on batches of n/2 to n rows."""
    rejected: dict[str, str] = dc_field(default_factory=dict)
    """Candidates not taken for a reason other than speed (cannot run here, or disagreed with float32)."""
    cached: bool = False

    def as_metrics(self, prefix: str = "base.train.mlp") -> dict:
        return {f"{prefix}_kernel": self.kernel, f"{prefix}_precision": self.precision,
                f"{prefix}_choice": self.reason}


def _signature(field: nn.Module, n: int, candidates: list[tuple[str, str]]) -> dict:
    """What a cached choice holds for: the machine, the field's MLP shapes, the candidates and the build of the
    C++ kernel (a choice made before a candidate existed, or with another build of it, is measured again)."""
    from codesign.bench import cpu_flags, cpu_model
    from codesign.extensions import MLP_EXT_NAME

    dev = next(field.parameters()).device
    shapes = [list(p.shape) for name, p in field.named_parameters() if "net" in name]
    return {"cpu": cpu_model(), "flags": cpu_flags(), "torch": torch.__version__, "threads": torch.get_num_threads(),
            "device": str(dev), "mlp_shapes": shapes, "n": n, "candidates": [f"{k}/{p}" for k, p in candidates],
            "fused_build": MLP_EXT_NAME if any(k == "fused" for k, _ in candidates) else None}


def _key(sig: dict) -> str:
    return hashlib.sha1(json.dumps(sig, sort_keys=True).encode()).hexdigest()[:16]


def _read_cache(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


def kernel_candidates(field: nn.Module, kernel: str = "auto", precision: str = "auto") -> list[tuple[str, str]]:
    """The ``(kernel, precision)`` pairs worth timing for ``field``; ``"auto"`` leaves that part open.

    bfloat16 is left out on a CPU without bf16 units (there it ran ten times slower than float32) unless asked
    for by name; on CUDA it is always in. The fused kernel is float32 on CPU only, and in only where its C++
    build works (or when asked for by name: it then falls back to eager, as every kernel does off its ground).
    """
    cpu = next(field.parameters()).device.type == "cpu"
    bf16_ok = precision == "bfloat16" or not cpu or has_bf16_units()
    fused_ok = kernel == "fused" or (cpu and fused_available())
    return [(k, p) for k in (KERNELS if kernel == "auto" else (kernel,))
            for p in (PRECISIONS if precision == "auto" else (precision,))
            if (p == "float32" or bf16_ok) and (k != "fused" or (p == "float32" and fused_ok))]


def _fwd_bwd(field: nn.Module, enc: Tensor, d: Tensor) -> tuple[Tensor, Tensor, list[Tensor]]:
    """The field's two MLP heads, forward and backward, on grid features ``enc`` (N, L*F): (raw density, rgb,
    gradients of the heads' parameters and of ``enc``)."""
    nets = [p for m in (field.density_net, field.color_net) for p in m.parameters()]
    for p in nets:
        p.grad = None
    k = field.encoding.out_dim
    coarse = enc[:, :k].contiguous().requires_grad_(True)  # laid out as the lookups return them
    fine = enc[:, k:].contiguous().requires_grad_(True) if k < enc.shape[1] else None
    raw, geo = field.density_head(coarse)
    rgb = field.colour_head(geo, fine, d)
    (raw.sum() * 1e-2 + rgb.sum()).backward()
    grads = [p.grad.detach().clone() for p in nets] + [t.grad.detach().clone() for t in (coarse, fine) if t is not None]
    return raw.detach(), rgb.detach(), grads


def _agrees(ref: tuple, got: tuple, precision: str) -> str | None:
    """None if ``got`` (sigma, rgb, grads) matches ``ref`` within the precision's tolerance, else why not."""
    tol = 3e-2 if precision == "bfloat16" else 1e-4
    r_ref, c_ref, g_ref = ref
    r_got, c_got, g_got = got
    if not (torch.isfinite(r_got).all() and torch.isfinite(c_got).all()):
        return "non-finite outputs"
    dr = float((r_got - r_ref).abs().max() / (r_ref.abs().max() + 1e-6))
    dc = float((c_got - c_ref).abs().max())
    cos = min(float(F.cosine_similarity(a.flatten().double(), b.flatten().double(), dim=0))
              for a, b in zip(g_ref, g_got) if a.norm() > 0)
    if dr > tol or dc > tol or cos < 1 - tol:
        return (f"disagrees with eager float32 (raw density err {dr:.2g} of its range, rgb max err {dc:.2g}, "
                f"lowest gradient cosine {cos:.5f})")
    return None


def _quiet_compile():
    """torch logs "No CUDA runtime is found" when inductor builds C++ on a CPU-only machine: noise, silenced."""
    import contextlib
    import logging

    @contextlib.contextmanager
    def ctx():
        log = logging.getLogger("torch.utils.cpp_extension")
        old = log.level
        log.setLevel(logging.ERROR)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                yield
        finally:
            log.setLevel(old)

    return ctx()


def _inputs(field: nn.Module, n: int, seed: int) -> tuple[Tensor, Tensor]:
    gen = torch.Generator().manual_seed(seed)
    dev = field.aabb.device
    enc = (torch.rand(n, field.grid_features, generator=gen) - 0.5).to(dev)  # features of a trained grid's size
    d = F.normalize(torch.randn(n, 3, generator=gen), dim=-1).to(dev)
    return enc, d


WARM_UP_SIZES = (1024, 65536)
"""Batch sizes a warm-up runs: inductor specialises its graphs for batches up to 4096 rows and above."""


def warm_up(field: nn.Module, seed: int = 0) -> None:
    """Run the field's MLP heads forward and backward as training would: compiles them now, not in step 1."""
    saved = [(p, None if p.grad is None else p.grad.clone()) for p in field.parameters()]
    was_training = field.training
    field.train()
    try:
        with _quiet_compile():
            for n in WARM_UP_SIZES:
                _fwd_bwd(field, *_inputs(field, n, seed))
    finally:
        for p, g in saved:
            p.grad = g
        field.train(was_training)


def choose_mlp_kernel(
    field: nn.Module,
    *,
    n: int = 16384,
    repeats: int = 9,
    cache: Path | None | Literal[False] = None,
    candidates: list[tuple[str, str]] | None = None,
    announce: Callable[[str], None] | None = None,
    seed: int = 0,
) -> KernelChoice:
    """Time the field's MLP heads with each kernel this machine can run; set and return the fastest that agrees.

    Args:
        field: a :class:`~codesign.fields.grid.GridField` (its ``mlp_kernel`` and ``mlp_precision`` are set
            to the choice; its parameters and gradients are left as they were).
        n: samples per timed batch, at most (batches run from n/2 to n rows, the size of a renderer's density
            segments and colour passes in training; random grid features and directions: the MLPs' cost does
            not depend on the values, and leaving the grid lookup out keeps its noise out of the comparison).
        repeats: timed repeats per candidate (median), after one warm-up run that also compiles.
        cache: the JSON file choices are kept in per machine and field shape (``None``: :func:`kernel_cache_path`;
            ``False``: measure every time, keep nothing).
        candidates: ``(kernel, precision)`` pairs to try (default: every kernel; bfloat16 only on CPUs with bf16
            units). Eager float32 is always measured: it is the reference the others must match.
        announce: told one line before measuring (a first compile takes a while) and the outcome.
    """
    if not hasattr(field, "mlp_kernel") or not hasattr(field, "mlp_precision"):
        raise TypeError(f"choose_mlp_kernel: {type(field).__name__} has no mlp_kernel / mlp_precision")
    cache_path = kernel_cache_path() if cache is None else cache
    cands = list(candidates) if candidates is not None else kernel_candidates(field)
    if ("eager", "float32") not in cands:
        cands.insert(0, ("eager", "float32"))
    sig = _signature(field, n, cands)
    key = _key(sig)
    if cache_path:
        hit = _read_cache(Path(cache_path)).get(key)
        if hit and hit.get("kernel") in KERNELS and hit.get("precision") in PRECISIONS:
            choice = KernelChoice(hit["kernel"], hit["precision"], hit.get("reason", ""), hit.get("ms", {}),
                                  hit.get("rejected", {}), cached=True)
            field.mlp_kernel, field.mlp_precision = choice.kernel, choice.precision
            if choice.kernel == "compiled":  # load (or build) the compiled heads now, not in the first step
                warm_up(field, seed)
            if announce is not None:
                announce(f"MLP kernel: {choice.reason} (measured earlier on this machine: {cache_path})")
            return choice
    if announce is not None:
        announce(f"measuring the MLP kernels ({', '.join(k + '/' + p for k, p in cands)}) on this machine; "
                 "a first compile takes ~30-40 s, the choice is cached")
    enc, d = _inputs(field, n, seed)
    was_training = field.training
    saved = [(p, None if p.grad is None else p.grad.clone()) for p in field.parameters()]
    field.train()
    ms: dict[str, float] = {}
    rejected: dict[str, str] = {}
    runnable: list[tuple[str, str]] = []
    try:
        ref = None
        for kernel, precision in cands:  # warm-up (compiles) and the agreement check
            name = f"{kernel}/{precision}"
            field.mlp_kernel, field.mlp_precision = kernel, precision
            try:
                with _quiet_compile():
                    _fwd_bwd(field, enc[:WARM_UP_SIZES[0]], d[:WARM_UP_SIZES[0]])
                    got = _fwd_bwd(field, enc, d)
            except Exception as exc:  # noqa: BLE001 - a kernel that cannot run here is not a choice
                rejected[name] = f"cannot run here: {type(exc).__name__}: {first_line(exc)[:160]}"
                continue
            why = None if ref is None else _agrees(ref, got, precision)
            ref = got if ref is None else ref
            if why is not None:
                rejected[name] = why
                continue
            runnable.append((kernel, precision))
        times: dict[str, list[float]] = {f"{k}/{p}": [] for k, p in runnable}
        # Batches of changing size, as a renderer's are (a kernel that rebuilds itself per shape shows it here);
        # round-robin, so a change of machine load hits every candidate alike.
        sizes = [max(2, int(m)) for m in torch.linspace(n / 2, n, repeats).tolist()]
        for kernel, precision in runnable:  # untimed: kernels built per shape are built once, as over a training
            field.mlp_kernel, field.mlp_precision = kernel, precision
            for m in sizes:
                _fwd_bwd(field, enc[:m], d[:m])
        for m in sizes:
            for kernel, precision in runnable:
                field.mlp_kernel, field.mlp_precision = kernel, precision
                t0 = time.perf_counter()
                _fwd_bwd(field, enc[:m], d[:m])
                times[f"{kernel}/{precision}"].append((time.perf_counter() - t0) * n / m)
        ms = {k: 1e3 * statistics.median(v) for k, v in times.items()}
    finally:
        for p, g in saved:
            p.grad = g
        field.train(was_training)
    base = ms.get("eager/float32")
    best = min(ms, key=ms.get) if ms else "eager/float32"
    if base is None or best == "eager/float32" or ms[best] * MIN_GAIN > base:
        kernel, precision = "eager", "float32"
        reason = "eager float32: no other kernel measured >= 5 % faster" if base is not None else "eager float32"
    else:
        kernel, precision = best.split("/")
        reason = f"{best}: {base / ms[best]:.2f}x eager float32 ({ms[best]:.1f} vs {base:.1f} ms per {n} samples)"
    field.mlp_kernel, field.mlp_precision = kernel, precision
    choice = KernelChoice(kernel, precision, reason, ms, rejected)
    if cache_path:
        from codesign.io import atomic_write_json

        store = _read_cache(Path(cache_path))
        store[key] = asdict(choice) | {"signature": sig}
        store[key].pop("cached", None)
        try:
            Path(cache_path).parent.mkdir(parents=True, exist_ok=True)
            atomic_write_json(cache_path, store)
        except OSError:
            pass  # a read-only home: the choice still holds for this run
    if announce is not None:
        announce(f"MLP kernel: {reason}")
    return choice
