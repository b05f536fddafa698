"""One self-contained HTML page per run (matplotlib figures and images inlined as base64 PNG).

Reads only the run folder: ``metrics.json``, ``history.json`` (co-design curves), ``train_history.json``
(base-field curve), ``sweep.json`` (λ Pareto front), ``images/heldout_*`` (composites and estimator outputs),
``texture/texture_before.png`` + ``texture/texture.png`` (the baked change → ΔE2000 heat map) and
``images/mitsuba/<light>/*`` (cross-check renders). Missing parts are left out with a line saying so.
"""

from __future__ import annotations

import base64
import html
import io
import json
import re
from pathlib import Path
from typing import Any

import numpy as np

from codesign.io import atomic_write_text

__all__ = ["write_report"]

_CSS = """
body{font-family:system-ui,sans-serif;margin:24px auto;max-width:1100px;color:#222}
h1{font-size:1.6em} h2{border-bottom:1px solid #ccc;padding-bottom:4px;margin-top:32px}
table{border-collapse:collapse;margin:8px 0} td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}
th{background:#f3f3f3} td.l,th.l{text-align:left} .grid img{width:128px;image-rendering:pixelated;margin:1px}
.grid td{padding:2px} .note{color:#666;font-size:.9em} .kpi{font-size:1.1em} .ok{color:#070} .bad{color:#a00}
"""


def _png_b64(data: bytes) -> str:
    return "data:image/png;base64," + base64.b64encode(data).decode("ascii")


def _img_tag(path: Path, title: str = "") -> str:
    return f'<img src="{_png_b64(path.read_bytes())}" title="{html.escape(title)}">'


def _fig_tag(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, bbox_inches="tight")
    import matplotlib.pyplot as plt

    plt.close(fig)
    return f'<img src="{_png_b64(buf.getvalue())}">'


def _get(d: dict, dotted: str, default: Any = None) -> Any:
    node: Any = d
    for part in dotted.split("."):
        if not isinstance(node, dict) or part not in node:
            return default
        node = node[part]
    return node


def _fmt(v: Any) -> str:
    if v is None:
        return "–"
    if isinstance(v, float):
        return f"{v:.4g}"
    return html.escape(str(v))


def _table(rows: list[dict], cols: list[str] | None = None) -> str:
    if not rows:
        return '<p class="note">no rows</p>'
    cols = cols or list(rows[0].keys())
    head = "".join(f'<th class="{"l" if i == 0 else ""}">{html.escape(c)}</th>' for i, c in enumerate(cols))
    body = "".join(
        "<tr>" + "".join(f'<td class="{"l" if i == 0 else ""}">{_fmt(r.get(c))}</td>' for i, c in enumerate(cols)) + "</tr>"
        for r in rows
    )
    return f"<table><tr>{head}</tr>{body}</table>"


def _read_json(path: Path) -> Any:
    return json.loads(path.read_text()) if path.exists() else None


def _curves(history: list[dict], keys: list[str], title: str, xlabel: str = "step") -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = [k for k in keys if any(k in h and h[k] is not None for h in history)]
    if not keys:
        return ""
    fig, axes = plt.subplots(1, len(keys), figsize=(3.6 * len(keys), 2.8), squeeze=False)
    x = [h.get("step", i) for i, h in enumerate(history)]
    for ax, k in zip(axes[0], keys):
        ax.plot(x, [h.get(k) for h in history], lw=1.2)
        ax.set_title(k, fontsize=9)
        ax.set_xlabel(xlabel, fontsize=8)
        ax.grid(alpha=0.3)
    fig.suptitle(title, fontsize=10)
    return _fig_tag(fig)


def _pareto(sweep: list[dict]) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(4.5, 3.2))
    xs = [s.get("delta_e_mean") for s in sweep]
    ys = [s.get("iou_after") for s in sweep]
    ax.plot(xs, ys, "o-")
    for s, x, y in zip(sweep, xs, ys):
        if x is not None and y is not None:
            ax.annotate(f"λ={s.get('lam'):.0e}", (x, y), fontsize=7, xytext=(3, 3), textcoords="offset points")
    ax.set_xlabel("mean ΔE2000 on the object")
    ax.set_ylabel("held-out IoU after")
    ax.grid(alpha=0.3)
    ax.set_title("λ sweep: task metric vs change", fontsize=10)
    return _fig_tag(fig)


def _delta_e_heatmap(before: Path, after: Path) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from PIL import Image
    from skimage.color import deltaE_ciede2000, rgb2lab

    a = np.asarray(Image.open(before).convert("RGB"), dtype=np.float32) / 255.0
    b = np.asarray(Image.open(after).convert("RGB"), dtype=np.float32) / 255.0
    if a.shape != b.shape:
        return '<p class="note">texture sizes differ; no ΔE map</p>'
    step = max(1, a.shape[0] // 512)  # a 512-px map is plenty to see where the change sits
    de = deltaE_ciede2000(rgb2lab(a[::step, ::step]), rgb2lab(b[::step, ::step]))
    fig, axes = plt.subplots(1, 3, figsize=(11, 3.6))
    axes[0].imshow(a[::step, ::step]); axes[0].set_title("texture before", fontsize=9)
    axes[1].imshow(b[::step, ::step]); axes[1].set_title("texture after (baked)", fontsize=9)
    im = axes[2].imshow(de, cmap="magma", vmin=0, vmax=max(10.0, float(np.percentile(de, 99.5))))
    axes[2].set_title(f"ΔE2000 (texels: mean {de.mean():.2f}, max {de.max():.1f})", fontsize=9)
    fig.colorbar(im, ax=axes[2], fraction=0.046)
    for ax in axes:
        ax.axis("off")
    return _fig_tag(fig)


def _heldout_grid(images: Path) -> str:
    names = sorted({m.group(1) for p in images.glob("heldout_*_before.png") if (m := re.match(r"heldout_(\d+)_before\.png", p.name))})
    if not names:
        return '<p class="note">no held-out images in this run</p>'
    kinds = [("before", "composite before"), ("prob_before", "estimator before"),
             ("after", "composite after"), ("prob_after", "estimator after"), ("baked", "baked mesh (pyrender)"),
             ("prob_baked", "estimator on baked")]
    kinds = [(k, t) for k, t in kinds if (images / f"heldout_{names[0]}_{k}.png").exists()]
    head = "<tr><th class='l'>frame</th>" + "".join(f"<th>{t}</th>" for _, t in kinds) + "</tr>"
    rows = []
    for n in names:
        cells = "".join(
            f"<td>{_img_tag(images / f'heldout_{n}_{k}.png', f'{n} {t}') if (images / f'heldout_{n}_{k}.png').exists() else ''}</td>"
            for k, t in kinds
        )
        rows.append(f"<tr><td class='l'>{html.escape(n)}</td>{cells}</tr>")
    return f"<table class='grid'>{head}{''.join(rows)}</table>"


def _mitsuba_grid(images: Path, per_light: int = 4) -> str:
    """The cross-check's renders (``images/mitsuba/<light>/<frame>_{before,after}[_prob].png``, as
    :func:`codesign.crosscheck.compare.crosscheck` writes them): per light, the first frames' before / after
    composites and the estimator's output on each."""
    root = images / "mitsuba"
    if not root.is_dir():
        return ""
    out = []
    for light in sorted(p for p in root.iterdir() if p.is_dir()):
        stems = sorted({p.name[: -len("_before.png")] for p in light.glob("*_before.png")})[:per_light]
        tiles = []
        for stem in stems:
            for suffix in ("before", "before_prob", "after", "after_prob"):
                f = light / f"{stem}_{suffix}.png"
                if f.is_file():
                    tiles.append(_img_tag(f, f"{light.name}: {stem} {suffix.replace('_', ' ')}"))
        if tiles:
            out.append(f"<h3>{html.escape(light.name)}: before, estimator, after, estimator</h3><div class='grid'>"
                       + "".join(tiles) + "</div>")
    return "".join(out)


def write_report(run_dir: str | Path) -> Path:
    """Write ``run_dir/report.html`` from what the run folder holds; returns its path."""
    run = Path(run_dir)
    m = _read_json(run / "metrics.json") or {}
    cfg_text = (run / "config.toml").read_text() if (run / "config.toml").exists() else ""
    parts = [f"<h1>codesign run — {html.escape(str(_get(m, 'scene.name', run.name)))}</h1>"]

    b_iou, a_iou = _get(m, "heldout.before.iou"), _get(m, "heldout.after.iou")
    if b_iou is not None:
        de_mean, de_p95 = _get(m, "change.delta_e2000.mean"), _get(m, "change.delta_e2000.p95")
        b_sr, a_sr = _get(m, "heldout.before.success_rate"), _get(m, "heldout.after.success_rate")
        if b_sr is not None:
            parts.append(f"<p class='kpi'>Held-out success rate ({html.escape(str(_get(m, 'estimator.task', '')))}) "
                         f"<b>{_fmt(b_sr)} → {_fmt(a_sr)}</b> over {_fmt(_get(m, 'heldout.frames'))} frames.</p>")
        parts.append(
            f"<p class='kpi'>Held-out IoU <b>{_fmt(b_iou)} → {_fmt(a_iou)}</b>, mean target probability "
            f"{_fmt(_get(m, 'heldout.before.mean_prob'))} → {_fmt(_get(m, 'heldout.after.mean_prob'))}; "
            f"change on the object: mean ΔE2000 <b>{_fmt(de_mean)}</b>, p95 {_fmt(de_p95)}; "
            f"optimisation {_fmt(_get(m, 'timing.optimize_s'))} s.</p>"
        )
        p = _get(m, "heldout.wilcoxon_p")
        if p is not None:
            parts.append(f"<p class='note'>Paired Wilcoxon signed-rank test over held-out frames (IoU after vs before): p = {_fmt(p)}.</p>")

    parts.append("<h2>Held-out frames: before / after</h2>" + _heldout_grid(run / "images"))

    change = _get(m, "change", {}) or {}
    de = change.get("delta_e2000", {}) if isinstance(change, dict) else {}
    if de:
        rows = [{"measure": k, "value": v} for k, v in de.items()]
        rows += [{"measure": k, "value": v} for k, v in change.items() if not isinstance(v, dict)]
        parts.append("<h2>Size of the change (held-out frames, object pixels)</h2>" + _table(rows))

    tb, ta = run / "texture" / "texture_before.png", run / "texture" / "texture.png"
    if tb.exists() and ta.exists():
        parts.append("<h2>The change on the texture</h2>" + _delta_e_heatmap(tb, ta))
        bake = _get(m, "bake", {}) or {}
        if bake:
            parts.append(_table([{"bake check": k, "value": v} for k, v in bake.items() if not isinstance(v, dict)]))

    hist = _read_json(run / "history.json")
    if hist:
        parts.append("<h2>Co-design curves</h2>" + _curves(hist, ["loss", "task_loss", "budget", "budget.delta_e", "train_iou", "train_success"], "co-design"))
    thist = _read_json(run / "train_history.json")
    if thist:
        parts.append("<h2>Base NeRF training</h2>" + _curves(thist, ["loss", "psnr"], "base field"))
    base = _get(m, "base", {}) or {}
    if base:
        flat = [{"base field": k, "value": v} for k, v in _flatten(base).items()]
        parts.append(_table(flat))

    sweep = _read_json(run / "sweep.json")
    if sweep:
        parts.append("<h2>λ sweep (Pareto front)</h2>" + _pareto(sweep) + _table(sweep))

    cc = _get(m, "crosscheck", {}) or {}
    if cc:
        rows = [
            {"light": k, "success before": _get(v, "before.success_rate"), "success after": _get(v, "after.success_rate"),
             "IoU before": _get(v, "before.iou"), "IoU after": _get(v, "after.iou"),
             "gain": (_get(v, "after.iou") - _get(v, "before.iou")) if _get(v, "after.iou") is not None and _get(v, "before.iou") is not None else None,
             "transfer": _get(v, "transfer_ratio")}
            for k, v in cc.items() if isinstance(v, dict) and "before" in v
        ]
        parts.append("<h2>Mitsuba 3 cross-check (baked mesh, held-out frames)</h2>" + _table(rows))
        parts.append(f"<p>Transfer ratio (Mitsuba gain / NeRF gain): <b>{_fmt(cc.get('transfer_ratio'))}</b></p>")
        fid = cc.get("fidelity")
        if isinstance(fid, dict):
            parts.append(_table([{"fidelity (Mitsuba vs base NeRF)": k, "value": v} for k, v in fid.items()]))
        parts.append(_mitsuba_grid(run / "images"))
    elif _get(m, "crosscheck_skipped"):
        parts.append(f"<h2>Mitsuba 3 cross-check</h2><p class='note'>skipped: {html.escape(str(_get(m, 'crosscheck_skipped')))}</p>")

    timing = _get(m, "timing", {}) or {}
    if timing:
        parts.append("<h2>Timing</h2>" + _table([{"stage": k, "seconds": v} for k, v in timing.items()]))
    if cfg_text:
        parts.append(f"<h2>Config</h2><pre>{html.escape(cfg_text)}</pre>")

    page = f"<!doctype html><html><head><meta charset='utf-8'><title>codesign report</title><style>{_CSS}</style></head><body>{''.join(parts)}</body></html>"
    return atomic_write_text(run / "report.html", page)


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flatten(v, key + "."))
        elif not isinstance(v, list):
            out[key] = v
    return out
