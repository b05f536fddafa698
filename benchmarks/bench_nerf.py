"""Base-field benchmark: vanilla NeRF MLP vs the fast grid field at equal wall time, and samples per ray.

(a) Both fields are trained on the same views for the same training seconds; held-out object PSNR is probed
    during training (on fixed object pixels of held-out views; probe time is not counted as training time),
    giving PSNR-vs-time curves side by side, then both are scored with :func:`codesign.evaluation.evaluate_views`
    on the same held-out views.
(b) The trained fast field is rendered with different coarse/fine sample counts (and with the occupancy grid /
    early termination off) : PSNR vs ms per image.
(c) Super-resolution (seed 003): the fast field trained on 1/4-resolution views renders held-out views at full
    resolution, compared per image with nearest/bilinear/bicubic upsampling of the low-resolution ground truth
    (Wilcoxon signed-rank per metric), as a Markdown table.

(d) Field throughput: forward+backward samples per second of each field alone (density and colour of random
    points in the box, 2^15 per call, best and median of 5), with 1 and 2 intra-op threads.

Datasets: the real YCB soup can (``../shared``; skipped when absent) and the default procedural can, both
rendered with pyrender at 128x128 from 100 directions; every 8th view is held out (13), 87 train.

Usage (results go to ``--out DIR``, by default the ``results`` folder beside this script, which git ignores;
copy what a figure cites into ``benchmarks/figures/``):
    .venv/bin/python benchmarks/bench_nerf.py --seconds 180
    .venv/bin/python benchmarks/bench_nerf.py --seconds 20 --datasets default --quick   # smoke run
    .venv/bin/python benchmarks/bench_nerf.py --parts sr --sr-seconds 60                # (c) only

The machine is shared with other sessions: every timing is noisy (quote them as such). One intra-op thread is
used by default (``--threads``), which on a loaded 2-core machine is much faster than two.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import sys
import time
from pathlib import Path

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import torch  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from codesign.data.types import ViewDataset  # noqa: E402
from codesign.evaluation import evaluate_views  # noqa: E402
from codesign.io import atomic_write_bytes, atomic_write_json, atomic_write_text  # noqa: E402
from codesign.optim.callbacks import ProbeCallback  # noqa: E402
from codesign.optim.train import train_field, train_settings  # noqa: E402
from codesign.render import RenderSettings, render_rays  # noqa: E402

YCB = REPO.parent / "shared" / "assets" / "ycb" / "005_tomato_soup_can" / "textured.obj"


def load_dataset(name: str, count: int, res: int) -> tuple[ViewDataset, ViewDataset] | None:
    import trimesh

    from codesign.data.procedural import make_can
    from codesign.data.synth import ViewCameras, render_views

    if name == "ycb":
        if not YCB.exists():
            print(f"[skip] YCB can not found at {YCB}")
            return None
        mesh = trimesh.load(YCB, process=False)
    elif name == "default":
        mesh = make_can()
    else:
        raise ValueError(f"unknown dataset {name!r}; use ycb or default")
    ds = render_views(mesh, cameras=ViewCameras(count=count, resolution=(res, res)))
    held = list(range(0, count, 8))
    return ds.subset([i for i in range(count) if i not in held]), ds.subset(held)


def probe_rays(held: ViewDataset, n: int, seed: int = 0) -> dict[str, torch.Tensor]:
    """Fixed random object pixels (inside the masks dilated by 2 px) of the held-out views."""
    from codesign.geometry.camera import pixel_rays

    g = torch.Generator().manual_seed(seed)
    m = torch.nn.functional.max_pool2d(held.masks[:, None], 5, 1, 2)[:, 0] > 0.5
    idx = torch.nonzero(m)
    pick = idx[torch.randperm(idx.shape[0], generator=g)[:n]]
    os_, ds_ = [], []
    for v, row, col in pick.tolist():
        o, d = pixel_rays(held.intrinsics[v], held.c2w[v], pixels=torch.tensor([[col + 0.5, row + 0.5]]))
        os_.append(o)
        ds_.append(d)
    return {"o": torch.cat(os_), "d": torch.cat(ds_), "rgb": held.images[pick[:, 0], pick[:, 1], pick[:, 2]]}


def probe_psnr(field, rays, render_kw: dict):
    """A :class:`ProbeCallback` measure: held-out object PSNR of ``field`` on the fixed rays ``rays``."""

    def measure(s) -> dict:
        was = field.training
        field.eval()
        with torch.no_grad():
            settings = RenderSettings(**render_kw)
            rgb = torch.cat([render_rays(o, d, field, settings)["rgb"]
                             for o, d in zip(rays["o"].split(4096), rays["d"].split(4096))])
        field.train(was)
        psnr = -10 * math.log10(max(float(((rgb.clamp(0, 1) - rays["rgb"]) ** 2).mean()), 1e-10))
        print(f"    t={s.elapsed:6.1f}s step={s.step:6d} held-out object PSNR {psnr:.2f} dB", flush=True)
        return {"psnr": psnr}

    return measure


class DensityScaled(torch.nn.Module):
    """``sigma * k`` around a field: densities per box length instead of per metre (``k = 1 / box extent``).

    Diagnostic for ``--scale-density``: with metre units a small object needs σ in the thousands, and a field
    whose density starts near 1 /m is almost transparent, so geometry gradients are tiny at the start.
    """

    def __init__(self, field: torch.nn.Module, k: float) -> None:
        super().__init__()
        self.field, self.k = field, float(k)
        self.register_buffer("aabb", field.aabb.clone())

    def density(self, x):
        return self.field.density(x) * self.k

    def forward(self, x, d):
        s, c = self.field(x, d)
        return s * self.k, c


def configs(train: ViewDataset, quick: bool, scale_density: bool = False) -> dict[str, dict]:
    from codesign.fields import GridField, GridMLPSpec, GridSpec, NerfMLP, finest_grid_resolution

    aabb = train.aabb
    # Field capacity follows the data: finest grid = the finest pixel footprint on the object (closest camera
    # to the box surface, largest focal length); small hash tables keep Adam's per-step cost low on a CPU.
    dist = float(train.c2w[:, :3, 3].norm(dim=-1).min() - 0.5 * (aabb[1] - aabb[0]).norm())
    finest = finest_grid_resolution(aabb, max(K.fx for K in train.intrinsics), max(dist, 1e-3))
    k = 1.0 / float((aabb[1] - aabb[0]).max())

    def make_fast():
        return GridField(aabb=aabb, grid=GridSpec(finest_res=finest, log2_table_size=19),
                         mlp=GridMLPSpec(hidden=32, mlp_precision="bfloat16"))

    return {
        # Seed 002's vanilla configuration: 8x256 MLP, PE 10/4, 64 coarse + 64 fine samples (one network for
        # both passes here), raw_noise_std 1, lr 5e-4, 1024 rays per step; no occupancy grid.
        "vanilla": dict(
            make=lambda: NerfMLP(aabb=aabb),
            train=dict(batch_rays=1024, lr=5e-4, n_samples=64, n_importance=64, raw_noise_std=1.0, occupancy=False,
                       adam_betas=(0.9, 0.999), adam_eps=1e-7),
        ),
        # The fast field: multi-resolution grid + tiny 32-wide MLPs (bfloat16 matmuls), occupancy grid, early
        # termination, colour only where the weight is non-negligible; small batches of 32 samples per ray in the
        # box (grid fields converge by steps), fast-forgetting occupancy grid (it must carve within a few hundred
        # steps). Measured at 60 s on the default scene (noisy): 256 rays / lr 3e-2 / 32 wide 21.2 dB, 512 / 5e-2
        # 20.8 dB, 256 / 5e-2 15.8 dB (unstable), 1024 / 1e-2 / 64 wide 15.5-17.2 dB, 4096 x 64 samples ~12 dB.
        "fast": dict(
            make=lambda: (DensityScaled(make_fast(), k) if scale_density else make_fast()),
            train=dict(batch_rays=256, lr=3e-2, n_samples=32, n_importance=0, occupancy_decay=0.6),
        ),
    }


def run_dataset(name: str, args) -> dict | None:
    t0 = time.time()
    data = load_dataset(name, args.count, args.res)
    if data is None:
        return None
    train, held = data
    print(f"[{name}] {len(train)} train / {len(held)} held-out views at {args.res}px, rendered in {time.time() - t0:.1f}s")
    probe = probe_rays(held, args.probe_rays)
    eval_views = held.subset(list(range(min(args.eval_views, len(held)))))
    res = {"dataset": name, "train_views": len(train), "heldout_views": len(held), "fields": {}}
    trained = {}
    for kind, cfg in configs(train, args.quick, args.scale_density).items():
        torch.manual_seed(0)
        field = cfg["make"]()
        # Warm-up call outside the timer: a field may compile its kernel on first use (GridField's C++ ext).
        with torch.no_grad():
            x = train.aabb[0] + torch.rand(64, 3) * (train.aabb[1] - train.aabb[0])
            field(x, torch.nn.functional.normalize(torch.randn(64, 3), dim=-1))
        tk = dict(cfg["train"])
        probe_kw = dict(near=0.0, far=1e6, aabb=train.aabb, n_samples=tk["n_samples"],
                        n_importance=tk["n_importance"], background=torch.tensor(train.background))
        pr = ProbeCallback(probe_psnr(field, probe, probe_kw), args.probe_every)
        print(f"  [{name}/{kind}] training {args.seconds:.0f}s ...", flush=True)
        r = train_field(field, train, **train_settings(max_seconds=args.seconds, seed=0, callbacks=(pr,), progress=False,
                                                       **tk))
        t1 = time.time()
        ev = evaluate_views(field, eval_views, **r.render_kwargs)
        ev_s = time.time() - t1
        ms = 1000 * ev_s / len(eval_views)
        print(f"  [{name}/{kind}] {r.steps} steps; held-out object PSNR {ev['mean']['psnr_object']:.2f} dB, "
              f"full {ev['mean']['psnr_full']:.2f} dB, SSIM {ev['mean']['ssim']:.4f}; {ms:.0f} ms/image", flush=True)
        res["fields"][kind] = {
            "steps": r.steps, "train_seconds": r.elapsed, "curve": pr.curve, "eval": ev["mean"],
            "eval_views": len(eval_views), "ms_per_image": ms, "lpips_message": ev["lpips_message"],
            "config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in tk.items()},
        }
        trained[kind] = (field, r)
    f, r = trained["fast"]
    res["fields"]["fast"]["eval_all_heldout"] = evaluate_views(f, held, **r.render_kwargs)["mean"]
    res["throughput"] = {}
    for kind, (fld, _) in trained.items():
        res["throughput"][kind] = [field_throughput(fld, train.aabb, th) for th in (1, 2)]
        for tp in res["throughput"][kind]:
            print(f"  [{name}/{kind}] field fwd+bwd, {tp['threads']} thread(s): {tp['best'] / 1e3:.0f}k samples/s best, "
                  f"{tp['median'] / 1e3:.0f}k median")
    res["samples_table"] = samples_table(f, r, eval_views)
    return res


def field_throughput(field: torch.nn.Module, aabb: torch.Tensor, threads: int, n: int = 2**15, reps: int = 5) -> dict:
    """Forward+backward samples/s of ``field(x, d)`` on random points of the box (best and median of ``reps``)."""
    old = torch.get_num_threads()
    torch.set_num_threads(threads)
    g = torch.Generator().manual_seed(0)
    x = aabb[0] + torch.rand(n, 3, generator=g) * (aabb[1] - aabb[0])
    d = torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=-1)
    ts = []
    for i in range(reps + 1):
        t = time.perf_counter()
        s, c = field(x, d)
        (s.sum() + c.sum()).backward()
        if i > 0:  # the first call warms up (allocations, kernel build)
            ts.append(time.perf_counter() - t)
    field.zero_grad(set_to_none=True)
    torch.set_num_threads(old)
    ts.sort()
    return {"threads": threads, "samples": n, "best": n / ts[0], "median": n / ts[len(ts) // 2]}


def samples_table(field, r, views: ViewDataset) -> list[dict]:
    rows = []
    base = dict(r.render_kwargs)
    grid = base.pop("occupancy")
    base.pop("n_samples"), base.pop("n_importance"), base.pop("early_stop_eps")
    for ns, ni, occ, es in [(16, 0, True, 1e-4), (24, 0, True, 1e-4), (32, 0, True, 1e-4), (48, 0, True, 1e-4),
                            (64, 0, True, 1e-4), (128, 0, True, 1e-4), (32, 32, True, 1e-4), (32, 0, False, 1e-4),
                            (32, 0, False, 0.0)]:
        t = time.time()
        ev = evaluate_views(field, views, n_samples=ns, n_importance=ni, occupancy=grid if occ else None,
                            early_stop_eps=es, use_lpips=False, **base)
        ms = 1000 * (time.time() - t) / len(views)
        rows.append({"n_samples": ns, "n_importance": ni, "occupancy": occ, "early_stop_eps": es,
                     "psnr_object": ev["mean"]["psnr_object"], "ms_per_image": ms})
        print(f"    samples {ns:4d}+{ni:3d} occ={occ!s:5} es={es:g}: {ev['mean']['psnr_object']:.2f} dB, {ms:.0f} ms/image")
    return rows


def write_outputs(results: list[dict], args) -> None:
    out = Path(args.out)
    meta = {"seconds": args.seconds, "threads": args.threads, "machine": platform.platform(),
            "cpus": os.cpu_count(), "note": "shared machine; timings are noisy", "torch": torch.__version__}
    atomic_write_json(out / "bench_nerf.json", {"meta": meta, "results": results})
    lines = [f"# bench_nerf — {args.seconds:.0f} s training per field, {args.threads} thread(s), shared machine (noisy timings)", ""]
    lines += ["## (a) vanilla NeRF MLP vs fast grid field at equal training time", "",
              "| dataset | field | steps | held-out object PSNR | full PSNR | SSIM | ms/image (eval) |", "|---|---|---|---|---|---|---|"]
    for r in results:
        for k, f in r["fields"].items():
            e = f["eval"]
            lines.append(f"| {r['dataset']} | {k} | {f['steps']} | {e['psnr_object']:.2f} | {e['psnr_full']:.2f} | "
                         f"{e['ssim']:.4f} | {f['ms_per_image']:.0f} |")
        gap = r["fields"]["fast"]["eval"]["psnr_object"] - r["fields"]["vanilla"]["eval"]["psnr_object"]
        lines.append(f"| {r['dataset']} | fast − vanilla | | **{gap:+.2f} dB** | | | |")
    lines += ["", f"Evaluated on the first {results[0]['fields']['fast']['eval_views']} held-out views each; "
              "fast field on all held-out views: " + ", ".join(
                  f"{r['dataset']} {r['fields']['fast']['eval_all_heldout']['psnr_object']:.2f} dB" for r in results), ""]
    lines += ["## (b) samples per ray (fast field)", "",
              "| dataset | coarse | fine | occupancy | early stop | object PSNR | ms/image |", "|---|---|---|---|---|---|---|"]
    for r in results:
        for row in r["samples_table"]:
            lines.append(f"| {r['dataset']} | {row['n_samples']} | {row['n_importance']} | {row['occupancy']} | "
                         f"{row['early_stop_eps']:g} | {row['psnr_object']:.2f} | {row['ms_per_image']:.0f} |")
    lines += ["", "## (d) field forward+backward throughput (2^15 random samples per call, best / median of 5)", "",
              "| dataset | field | threads | samples/s best | samples/s median |", "|---|---|---|---|---|"]
    for r in results:
        for k, tps in r.get("throughput", {}).items():
            for tp in tps:
                lines.append(f"| {r['dataset']} | {k} | {tp['threads']} | {tp['best'] / 1e3:.0f}k | {tp['median'] / 1e3:.0f}k |")
    lines.append("")
    lines.append(results[0]["fields"]["fast"]["lpips_message"])
    atomic_write_text(out / "bench_nerf.md", "\n".join(lines) + "\n")
    try:
        import io

        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(1, len(results), figsize=(5 * len(results), 3.6), squeeze=False)
        for ax, r in zip(axes[0], results):
            for k, f in r["fields"].items():
                ax.plot([c["elapsed"] for c in f["curve"]], [c["psnr"] for c in f["curve"]], marker="o", label=k)
            ax.set_title(f"{r['dataset']} (held-out object PSNR)")
            ax.set_xlabel("training seconds (shared CPU)")
            ax.set_ylabel("PSNR [dB]")
            ax.grid(alpha=0.3)
            ax.legend()
        fig.tight_layout()
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=100)
        atomic_write_bytes(out / "bench_nerf_curves.png", buf.getvalue())
    except ImportError:
        print("matplotlib missing: no plot")
    print((out / "bench_nerf.md").read_text())


def run_super_resolution(name: str, args) -> str | None:
    """(c) Seed 003's protocol: train the fast field on 1/4-resolution views, render held-out views at 4x."""
    from codesign.evaluation import downsample_views, super_resolution_study
    from codesign.fields import GridField

    data = load_dataset(name, args.count, args.res)
    if data is None:
        return None
    train, held = data
    low = downsample_views(train, 4)
    torch.manual_seed(0)
    cfg = configs(low, True, args.scale_density)["fast"]
    field = cfg["make"]()
    with torch.no_grad():
        field(train.aabb[0] + torch.rand(64, 3) * (train.aabb[1] - train.aabb[0]),
              torch.nn.functional.normalize(torch.randn(64, 3), dim=-1))
    print(f"  [{name}/sr] training on {low.images.shape[2]}px views for {args.sr_seconds:.0f}s ...", flush=True)
    r = train_field(field, low, **train_settings(max_seconds=args.sr_seconds, seed=0, progress=False, **cfg["train"]))
    res = super_resolution_study(field, held, factor=4, **r.render_kwargs)
    head = (f"## (c) super-resolution x4 on {name}: fast field trained {r.elapsed:.0f} s ({r.steps} steps) on "
            f"{low.images.shape[2]}x{low.images.shape[1]} views, rendered at {args.res}x{args.res}\n\n")
    print(head + res.table)
    return head + res.table


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--datasets", default="ycb,default")
    p.add_argument("--seconds", type=float, default=180.0)
    p.add_argument("--count", type=int, default=100, help="views rendered (every 8th held out)")
    p.add_argument("--res", type=int, default=128)
    p.add_argument("--probe-rays", type=int, default=1024)
    p.add_argument("--probe-every", type=float, default=20.0)
    p.add_argument("--eval-views", type=int, default=2)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--quick", action="store_true")
    p.add_argument("--parts", default="ab,sr", help="ab: field comparison + samples table; sr: super-resolution")
    p.add_argument("--sr-seconds", type=float, default=60.0)
    p.add_argument("--sr-dataset", default="default")
    p.add_argument("--scale-density", action="store_true", help="wrap the fast field: sigma / box extent")
    p.add_argument("--out", default=str(REPO / "benchmarks" / "results"))
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    parts = {x.strip() for x in args.parts.split(",")}
    if "ab" in parts:
        results = [r for r in (run_dataset(n.strip(), args) for n in args.datasets.split(",")) if r is not None]
        if not results:
            raise SystemExit("no dataset could be loaded")
        write_outputs(results, args)
    if "sr" in parts:
        table = run_super_resolution(args.sr_dataset, args)
        if table is not None:
            atomic_write_text(Path(args.out) / "bench_nerf_sr.md", table)


if __name__ == "__main__":
    main()
