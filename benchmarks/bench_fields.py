"""Field throughput: samples/s forward+backward, lookup bandwidth vs a plain gather/scatter, MLP GFLOP/s vs matmul.

Usage::

    .venv/bin/python benchmarks/bench_fields.py [--n 262144] [--repeats 5] [--points rays|uniform] [--out F.json]

For each field configuration it measures, in the same process (so the references see the same machine load):

* ``samples/s``: wall clock, and ``samples_per_cpu_s`` = samples per second of this process's CPU time (less
  sensitive to other load on a shared machine; 500k samples/s on 2 cores needs >= 250k per CPU-second);
  one forward + backward of ``sigma.sum() + rgb.sum()`` on ``n`` samples (median of repeats; the
  best repeat is also shown because the machine is shared and timings are noisy);
* the grid lookup's effective bytes moved per second, forward and backward, next to a plain
  ``index_select`` gather and ``index_add_`` scatter-add of the same number of rows and the same indices (the
  practical memory-bound limit of a lookup on this machine);
* the MLPs' GFLOP/s (forward + backward = 3x the forward FLOPs) next to a plain ``(n, 64) @ (64, 64)`` matmul and
  the large-GEMM peak (2048^3) in float32 and bfloat16, and the percentage of the float32 peak;
* the MLP kernels (eager / ``torch.compile`` / the C++ fused kernel, float32 / bfloat16) as rows, and the one
  :func:`codesign.fields.kernels.choose_mlp_kernel` picks here (what training uses);

Samples: ``rays`` (default) puts ``n / 64`` random rays through the AABB with 64 ordered samples each, the
order a renderer produces; ``uniform`` draws i.i.d. points in the box (the worst case for caches).
Prints a Markdown table and a JSON object (also written to ``--out``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import sys
import time
from dataclasses import asdict
from pathlib import Path

import torch

from codesign.fields import GridField, GridMLPSpec, GridSpec, NerfMLP
from codesign.extensions import grid_ext_error, load_grid_ext, load_mlp_ext, mlp_ext_error
from codesign.bench import git_commit, machine_info
from codesign.fields.kernels import choose_mlp_kernel

AABB = torch.tensor([[-0.05, -0.05, -0.06], [0.05, 0.05, 0.06]])


def _samples(n: int, kind: str, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    if kind == "uniform":
        x = AABB[0] + (AABB[1] - AABB[0]) * torch.rand(n, 3, generator=gen)
        d = torch.nn.functional.normalize(torch.randn(n, 3, generator=gen), dim=-1)
        return x, d
    s = 64
    r = max(n // s, 1)
    centre, half = AABB.mean(0), (AABB[1] - AABB[0]) / 2
    d = torch.nn.functional.normalize(torch.randn(r, 3, generator=gen), dim=-1)
    through = centre + half * (torch.rand(r, 3, generator=gen) * 2 - 1) * 0.8
    t = torch.linspace(-1, 1, s) * float(half.norm())
    x = through[:, None, :] + t[None, :, None] * d[:, None, :]
    x = torch.maximum(torch.minimum(x, AABB[1]), AABB[0]).reshape(-1, 3)[:n]
    return x.contiguous(), d[:, None, :].expand(r, s, 3).reshape(-1, 3)[:n].contiguous()


def _time(fn, repeats: int, cpu: list | None = None) -> tuple[float, float]:
    """Median and best wall time of ``fn``; appends the median process CPU time to ``cpu`` if given."""
    fn()  # warm-up (and extension compile)
    ts, cs = [], []
    for _ in range(repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
        cs.append(time.process_time() - c0)
    if cpu is not None:
        cpu.append(statistics.median(cs))
    return statistics.median(ts), min(ts)


def _mlp_flops(mods: list[torch.nn.Module]) -> int:
    return sum(2 * m.in_features * m.out_features for mod in mods for m in mod.modules() if isinstance(m, torch.nn.Linear))


def bench_grid(name: str, field: GridField, x, d, repeats: int) -> dict:
    n = x.shape[0]
    enc = field.encoding
    itemsize = enc.table.element_size()
    L, F = enc.n_levels, enc.n_features

    def full():
        field.zero_grad(set_to_none=True)
        s, c = field(x, d)
        (s.sum() + c.sum()).backward()

    cpu: list = []
    med, best = _time(full, repeats, cpu)
    u = ((x - field.aabb[0]) / (field.aabb[1] - field.aabb[0])).contiguous()

    def lookup_fwd():
        with torch.no_grad():
            enc(u)

    y = enc(u)
    g = torch.ones_like(y)

    def lookup_bwd():
        enc.table.grad = None
        y.backward(g, retain_graph=True)

    fmed, _ = _time(lookup_fwd, repeats)
    bmed, _ = _time(lookup_bwd, repeats)
    rows = n * L * 8
    bytes_fwd = rows * F * itemsize + n * L * F * itemsize + n * 3 * itemsize
    bytes_bwd = 2 * rows * F * itemsize + n * L * F * itemsize + n * 3 * itemsize
    # Reference: the same rows gathered and scattered with plain torch ops (indices: the lookup's own corners).
    idx = _corner_indices(enc, u)
    table = enc.table.detach()
    src = torch.ones(rows, F, dtype=table.dtype)
    gmed, gbest = _time(lambda: table.index_select(0, idx), repeats)
    acc = torch.zeros_like(table)
    smed, sbest = _time(lambda: acc.index_add_(0, idx, src), repeats)
    bytes_gather = 2 * rows * F * itemsize + rows * 8
    bytes_scatter = 3 * rows * F * itemsize + rows * 8
    # MLP alone on the lookup's output.
    feat_in = y.detach().requires_grad_(True)
    def mlp():  # the field's two MLP heads by its own kernel and precision, on the lookup's output
        field.zero_grad(set_to_none=True)
        raw, geo = field.density_head(feat_in)
        c = field.colour_head(geo, None, d)
        (raw.sum() + c.sum()).backward()

    mmed, mbest = _time(mlp, repeats)
    flops = 3 * n * _mlp_flops([field.density_net, field.color_net])
    return {
        "field": name,
        "backend": enc.resolved_backend(u),
        "params_M": round(sum(p.numel() for p in field.parameters()) / 1e6, 3),
        "samples_per_s": n / med,
        "samples_per_s_best": n / best,
        "samples_per_cpu_s": n / cpu[0],
        "lookup_fwd_GBps": bytes_fwd / fmed / 1e9,
        "lookup_bwd_GBps": bytes_bwd / bmed / 1e9,
        "gather_ref_GBps": bytes_gather / gmed / 1e9,
        "scatter_ref_GBps": bytes_scatter / smed / 1e9,
        "lookup_fwd_ms": fmed * 1e3,
        "lookup_bwd_ms": bmed * 1e3,
        "mlp_fwd_bwd_ms": mmed * 1e3,
        "mlp_GFLOPs": flops / mmed / 1e9,
        "total_ms": med * 1e3,
    }


@torch.no_grad()
def _corner_indices(enc, u: torch.Tensor) -> torch.Tensor:
    from codesign.fields.grid import HASH_PRIMES

    out = []
    corners = torch.tensor([[(c >> 0) & 1, (c >> 1) & 1, (c >> 2) & 1] for c in range(8)])
    for lv in range(enc.n_levels):
        r = int(enc.res[lv])
        i0 = torch.floor(u * r).clamp(0, r - 1).long()
        i3 = i0[:, None, :] + corners[None]
        if bool(enc.hashed[lv]):
            idx = ((i3[..., 0] * HASH_PRIMES[0]) ^ (i3[..., 1] * HASH_PRIMES[1]) ^ (i3[..., 2] * HASH_PRIMES[2])) % int(enc.sizes[lv])
        else:
            idx = i3[..., 0] + i3[..., 1] * (r + 1) + i3[..., 2] * (r + 1) ** 2
        out.append(idx + int(enc.offsets[lv]))
    return torch.stack(out, 1).reshape(-1)


def bench_mlp_field(name: str, field: NerfMLP, x, d, repeats: int) -> dict:
    n = x.shape[0]

    def full():
        field.zero_grad(set_to_none=True)
        s, c = field(x, d)
        (s.sum() + c.sum()).backward()

    cpu: list = []
    med, best = _time(full, repeats, cpu)
    flops = 3 * n * _mlp_flops([field])
    return {
        "field": name,
        "backend": "torch",
        "params_M": round(sum(p.numel() for p in field.parameters()) / 1e6, 3),
        "samples_per_s": n / med,
        "samples_per_s_best": n / best,
        "samples_per_cpu_s": n / cpu[0],
        "mlp_GFLOPs": flops / med / 1e9,
        "total_ms": med * 1e3,
    }


def _can(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Analytic target: a soft-walled cylinder (a soup can) with a striped, label-like colour."""
    r = x[:, :2].norm(dim=-1)
    inside = torch.sigmoid((0.04 - r) * 2000) * torch.sigmoid((0.05 - x[:, 2].abs()) * 2000)
    sigma = 2000.0 * inside
    phi = torch.atan2(x[:, 1], x[:, 0])
    stripes = 0.5 + 0.5 * torch.sign(torch.sin(40 * x[:, 2])) * torch.cos(3 * phi)
    rgb = torch.stack([0.8 * stripes + 0.1, 0.2 + 0.3 * torch.cos(60 * x[:, 2]) ** 2, 0.5 - 0.4 * stripes], -1)
    return sigma, rgb.clamp(0, 1)


def fit_quality(name: str, field: GridField, steps: int, batch: int, gen: torch.Generator) -> dict:
    """Fit sigma (log-space) and rgb (inside the can) of :func:`_can` by regression; report held-out PSNR."""
    opt = torch.optim.Adam(field.parameters(), lr=1e-2, eps=1e-15)
    t0 = time.perf_counter()
    for _ in range(steps):
        x, d = _samples(batch, "uniform", gen)
        s_gt, c_gt = _can(x)
        s, c = field(x, d)
        w = (s_gt > 1000).float()
        loss = ((torch.log1p(s) - torch.log1p(s_gt)) ** 2).mean() + ((c - c_gt) ** 2 * w[:, None]).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    fit_s = time.perf_counter() - t0
    with torch.no_grad():
        x, d = _samples(2**16, "uniform", gen)
        s_gt, c_gt = _can(x)
        s, c = field(x, d)
        m = s_gt > 1000
        mse = ((c[m] - c_gt[m]) ** 2).mean().item()
        occ_err = ((s > 1000) != m).float().mean().item()
    return {"field": name, "fit_steps": steps, "fit_s": fit_s, "rgb_psnr_dB": -10 * math.log10(max(mse, 1e-12)),
            "occupancy_error": occ_err}


def matmul_ref(n: int, repeats: int) -> float:
    a, b = torch.randn(n, 64), torch.randn(64, 64)
    med, _ = _time(lambda: a @ b, repeats)
    return 2 * n * 64 * 64 / med / 1e9


def gemm_peak(dtype: torch.dtype, repeats: int, size: int = 2048) -> float:
    """GFLOP/s of a large square GEMM (``size``^3): the machine's practical matmul peak in ``dtype``."""
    a, b = torch.randn(size, size).to(dtype), torch.randn(size, size).to(dtype)
    med, _ = _time(lambda: a @ b, repeats)
    return 2 * size**3 / med / 1e9


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=2**18, help="samples per batch")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--points", choices=["rays", "uniform"], default="rays")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--skip-torch", action="store_true", help="skip the (slow) pure-PyTorch grid path")
    ap.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    ap.add_argument("--fit-steps", type=int, default=0, help="also fit an analytic can for this many steps")
    args = ap.parse_args()
    torch.manual_seed(args.seed)
    gen = torch.Generator().manual_seed(args.seed)
    x, d = _samples(args.n, args.points, gen)
    load_grid_ext()
    configs = {
        "GridField() default: dense L8 F2 16..128": dict(),
        "default, MLP bf16": dict(mlp=GridMLPSpec(mlp_precision="bfloat16")),
        "default, MLP compiled": dict(mlp=GridMLPSpec(mlp_kernel="compiled")),
        "default, MLP compiled bf16": dict(mlp=GridMLPSpec(mlp_kernel="compiled", mlp_precision="bfloat16")),
        "default, MLP fused (C++)": dict(mlp=GridMLPSpec(mlp_kernel="fused")),
        "dense L8 F4 16..128": dict(grid=GridSpec(n_levels=8, n_features=4, finest_res=128)),
        "hash L16 F2 16..512 T2^19": dict(grid=GridSpec(n_levels=16, n_features=2, finest_res=512, log2_table_size=19)),
    }
    results = []
    for name, kw in configs.items():
        results.append(bench_grid(name, GridField(aabb=AABB, **kw), x, d, args.repeats))
    # What training gets: the kernel choose_mlp_kernel measures fastest on this machine (no cache: measured now).
    auto = GridField(aabb=AABB)
    choice = choose_mlp_kernel(auto, cache=False)
    results.append(bench_grid(f"default, auto ({choice.kernel} {choice.precision})", auto, x, d, args.repeats))
    results[-1]["choice"] = asdict(choice)
    if not args.skip_torch:
        m = min(args.n, 2**16)
        results.append(
            bench_grid(
                "default grid, pure-torch lookup",
                GridField(aabb=AABB, grid=GridSpec(backend="torch")),
                x[:m],
                d[:m],
                max(2, args.repeats // 2),
            )
        )
    m = min(args.n, 2**14)
    results.append(bench_mlp_field("NerfMLP 8x256", NerfMLP(aabb=AABB), x[:m], d[:m], max(2, args.repeats // 2)))
    info = {
        "machine": platform.processor() or platform.machine(),
        "cores": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "seed": args.seed,
        "n": args.n,
        "points": args.points,
        "repeats": args.repeats,
        "extension": "ok" if load_grid_ext() is not None else f"failed: {grid_ext_error()}",
        "mlp_extension": "ok" if load_mlp_ext() is not None else f"failed: {mlp_ext_error()}",
        "matmul_ref_GFLOPs": matmul_ref(args.n, args.repeats),
        "gemm_peak_fp32_GFLOPs": gemm_peak(torch.float32, args.repeats),
        "gemm_peak_bf16_GFLOPs": gemm_peak(torch.bfloat16, args.repeats),
        "machine_info": machine_info(),
        "command": " ".join(["benchmarks/bench_fields.py", *sys.argv[1:]]),
        "commit": git_commit(),
        "load_avg": os.getloadavg()[0],
    }
    print(
        f"machine: {info['machine']}, {info['cores']} cores, torch {info['torch']}, threads {info['torch_threads']}, "
        f"seed {info['seed']}, n={args.n} ({args.points}), load avg {info['load_avg']:.1f}, "
        f"matmul (n,64)@(64,64): {info['matmul_ref_GFLOPs']:.1f} GFLOP/s; large-GEMM peak "
        f"{info['gemm_peak_fp32_GFLOPs']:.0f} GFLOP/s fp32, {info['gemm_peak_bf16_GFLOPs']:.0f} bf16\n"
    )
    for r in results:
        if "mlp_GFLOPs" in r:
            r["mlp_pct_fp32_peak"] = 100 * r["mlp_GFLOPs"] / info["gemm_peak_fp32_GFLOPs"]
    cols = [
        ("field", "{}"),
        ("backend", "{}"),
        ("params_M", "{}"),
        ("samples_per_s", "{:.3g}"),
        ("samples_per_s_best", "{:.3g}"),
        ("samples_per_cpu_s", "{:.3g}"),
        ("lookup_fwd_GBps", "{:.2f}"),
        ("lookup_bwd_GBps", "{:.2f}"),
        ("gather_ref_GBps", "{:.2f}"),
        ("scatter_ref_GBps", "{:.2f}"),
        ("lookup_fwd_ms", "{:.0f}"),
        ("lookup_bwd_ms", "{:.0f}"),
        ("mlp_fwd_bwd_ms", "{:.0f}"),
        ("mlp_GFLOPs", "{:.1f}"),
        ("mlp_pct_fp32_peak", "{:.0f}"),
        ("total_ms", "{:.0f}"),
    ]
    print("| " + " | ".join(c for c, _ in cols) + " |")
    print("|" + "---|" * len(cols))
    for r in results:
        print("| " + " | ".join(fmt.format(r[c]) if c in r else "-" for c, fmt in cols) + " |")
    fits = []
    if args.fit_steps > 0:
        for name, kw in configs.items():
            torch.manual_seed(args.seed)
            fits.append(fit_quality(name, GridField(aabb=AABB, **kw), args.fit_steps, 2**14, gen))
        print("\n| field | fit steps | fit s | rgb PSNR (dB) | occupancy error |\n|---|---|---|---|---|")
        for f in fits:
            print(f"| {f['field']} | {f['fit_steps']} | {f['fit_s']:.0f} | {f['rgb_psnr_dB']:.2f} | {f['occupancy_error']:.4f} |")
    blob = {"info": info, "results": results, "fits": fits}
    print("\n" + json.dumps(blob, indent=1))
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        tmp = args.out.with_suffix(args.out.suffix + ".tmp")
        tmp.write_text(json.dumps(blob, indent=1))
        os.replace(tmp, args.out)


if __name__ == "__main__":
    main()
