"""Black-box gradients: cosine of SPSA/NES estimates to the true gradient against the number of queries.

A toy segmentation net (TinyUNet, width 4, 32x32 input) is exported to ONNX; the true gradient of seed 001's
miss loss w.r.t. the input image comes from the converted module (autograd), the estimates from
onnxruntime queries (:mod:`codesign.adapters.blackbox`), with full-resolution directions (downsample 1) and
directions drawn at 1/4 resolution (downsample 4). Prints a table (and writes JSON with ``--out``); timings are
wall-clock on whatever machine runs it (noisy on a shared CPU).

    python benchmarks/bench_blackbox.py [--size 32] [--out OUT.json]
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import textwrap
import time
from pathlib import Path

import torch

from codesign.adapters import load_estimator
from codesign.adapters.zoo_nets import TinyUNet
from codesign.objectives import miss_loss


def _card(d: Path, size: int, gradient: str, queries: int = 2, downsample: int = 1, sigma: float = 1e-3) -> Path:
    p = d / f"{gradient}_{queries}_{downsample}.toml"
    extra = "" if gradient == "autograd" else f"\n[blackbox]\nqueries = {queries}\nsigma = {sigma}\nseed = 0\ndownsample = {downsample}\n"
    p.write_text(textwrap.dedent(f"""
        [estimator]
        kind = "onnx"
        path = "model.onnx"
        task = "segmentation"
        gradient = "{gradient}"
        [input]
        size = [{size}, {size}]
    """) + extra)
    return p


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=32)
    ap.add_argument("--queries", type=int, nargs="+", default=[20, 100, 400, 1000, 4000])
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    torch.manual_seed(0)
    net = TinyUNet(width=4).eval()
    s = args.size
    rows = []
    with tempfile.TemporaryDirectory() as td:
        d = Path(td)
        torch.onnx.export(net, torch.rand(1, 3, s, s), str(d / "model.onnx"), opset_version=17, dynamo=False,
                          input_names=["x"], output_names=["y"], dynamic_axes={"x": {0: "b"}, "y": {0: "b"}})
        img = torch.rand(1, 3, s, s)
        target = torch.zeros(1, s, s)
        target[:, s // 4 : 3 * s // 4, s // 3 : 2 * s // 3] = 1

        def grad_of(est):
            x = img.clone().requires_grad_(True)
            t = time.perf_counter()
            miss_loss(est(x), target).backward()
            return x.grad.flatten(), time.perf_counter() - t

        true, t_true = grad_of(load_estimator(_card(d, s, "autograd")))
        print(f"input {s}x{s}x3 = {3 * s * s} values; true gradient (autograd through onnx2torch) {t_true * 1e3:.1f} ms")
        print(f"{'method':>6} {'downsample':>10} {'queries':>8} {'cosine':>8} {'seconds':>8}")
        for method in ("spsa", "nes"):
            for down in (1, 4):
                for q in args.queries:
                    est = load_estimator(_card(d, s, method, q, down))
                    g, t = grad_of(est)
                    cos = float(torch.nn.functional.cosine_similarity(g, true, dim=0))
                    rows.append({"method": method, "downsample": down, "queries": q, "cosine": cos, "seconds": t})
                    print(f"{method:>6} {down:>10} {q:>8} {cos:>8.3f} {t:>8.2f}", flush=True)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        tmp = args.out.with_suffix(".tmp")
        tmp.write_text(json.dumps({"size": s, "rows": rows}, indent=2))
        os.replace(tmp, args.out)


if __name__ == "__main__":
    main()
