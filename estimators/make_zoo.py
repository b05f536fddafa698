"""Train and export the toy estimator zoo: ``tinyseg`` and ``tinyseg_miss`` (the default co-design target).

Run ``python estimators/make_zoo.py`` (``make estimators``; ``--evaluate-only`` re-measures the committed nets);
it is seeded and rewrites, for each net,
``estimators/NAME/{model.onnx (opset 17), model.pt (state dict), card.toml (onnx), card_torch.toml, metrics.json}``.

Data: procedural cans (:func:`codesign.data.procedural.make_can`) of many label hues, rendered with pyrender
(``lighting="flat"``) at random poses (0.25–0.6 m away, 128x128 frames with a 50° field of view) and
composited on random crops of scikit-image photos. The default scene's held-out backgrounds
(``stereo_motorcycle``, ``rocket``) are never used for training.

* ``tinyseg``: every can is a positive (mask = the can's mask) — it segments cans of all hues.
* ``tinyseg_miss``: cans whose label hue is within ``NEG_BAND`` degrees of the default (210°) are explicit
  negatives (mask = 0); cans at least ``POS_GAP`` degrees away are positives; hues in between are left out.
  A net merely not shown a hue band still finds such cans (measured on a prototype: IoU ≈ 0.5), so the miss
  has to be taught; the band is narrow so that a gentle colour change of the can flips the decision.

After training the script measures IoU on held-out frames and runs a 2D feasibility check for the miss net: a
smooth low-resolution colour offset on the can's pixels is optimised per frame for the task loss under a
ΔE2000 penalty, and the IoU reached is reported against the change's mean/p95 ΔE2000 (skimage). The figures
go into each card's ``[notes]``.
"""

from __future__ import annotations

import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import numpy as np
import torch
import torch.nn.functional as F

# torch's optimisers import torch._dynamo (and triton) lazily; doing that after pyrender has created its EGL
# (Mesa/LLVM) context segfaults on this stack, so import it first.
import torch._dynamo  # noqa: E402,F401

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from codesign.adapters.zoo_nets import tinyseg  # noqa: E402

SIZE = 128
FOV_DEG = 50.0
DIST = (0.25, 0.60)
DEFAULT_HUE = 210.0
NEG_BAND = 8.0
POS_GAP = 14.0
TRAIN_BACKGROUNDS = ["astronaut", "coffee", "chelsea", "cat", "immunohistochemistry", "hubble_deep_field", "retina",
                     "camera", "coins", "brick", "grass", "gravel", "moon", "page", "text", "clock", "horse"]
HELDOUT_BACKGROUNDS = ["stereo_motorcycle", "rocket"]
N_TRAIN = 1600
STEPS = 1000
BATCH = 16
CROP = 64
SEED = 0


def _atomic_write(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(tmp, 0o644)
    os.replace(tmp, path)


def _photo(name: str) -> np.ndarray:
    """A scikit-image sample photo as float32 (H, W, 3) in [0, 1] (grey photos repeated to 3 channels)."""
    import skimage.data

    img = getattr(skimage.data, name)()
    if isinstance(img, tuple):  # stereo pairs: the left image
        img = img[0]
    img = np.asarray(img)
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, -1)
    img = img[..., :3]
    img = img.astype(np.float32) / (255.0 if img.dtype == np.uint8 else max(float(img.max()), 1.0))
    return img


def _crop(photo: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A random square crop (a quarter to the full short side; a third of the time the centred full short
    side, as the scenes' backgrounds are), resized to SIZE, randomly flipped."""
    h, w = photo.shape[:2]
    if rng.random() < 1 / 3:
        side = min(h, w)
        y, x = (h - side) // 2, (w - side) // 2
        t = torch.from_numpy(np.ascontiguousarray(photo[y : y + side, x : x + side])).permute(2, 0, 1)[None]
        out = F.interpolate(t, size=(SIZE, SIZE), mode="bilinear", align_corners=False, antialias=True)[0]
        out = out.permute(1, 2, 0).numpy()
        return out[:, ::-1] if rng.random() < 0.5 else out
    side = int(rng.uniform(0.25, 1.0) * min(h, w))
    y, x = int(rng.integers(0, h - side + 1)), int(rng.integers(0, w - side + 1))
    t = torch.from_numpy(np.ascontiguousarray(photo[y : y + side, x : x + side])).permute(2, 0, 1)[None]
    t = F.interpolate(t, size=(SIZE, SIZE), mode="bilinear", align_corners=False, antialias=True)[0]
    out = t.permute(1, 2, 0).numpy()
    return out[:, ::-1] if rng.random() < 0.5 else out


def _intrinsics():
    from codesign.geometry.camera import Intrinsics

    f = 0.5 * SIZE / math.tan(math.radians(FOV_DEG / 2))
    return Intrinsics(fx=f, fy=f, cx=SIZE / 2, cy=SIZE / 2, width=SIZE, height=SIZE)


def _pose(rng: np.random.Generator) -> torch.Tensor:
    """Object-to-camera (OpenGL axes): half upright-ish (the scenes' pose sampler, tilt <= 45°), half a uniformly
    random rotation with the centre inside the middle 60% of the frame."""
    from scipy.spatial.transform import Rotation

    from codesign.data.frames import sample_object_pose

    if rng.random() < 0.5:
        bounds = np.array([[-0.034, -0.034, -0.051], [0.034, 0.034, 0.051]])
        return sample_object_pose(_intrinsics(), bounds, rng, distance=DIST, max_tilt_deg=45.0)
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=int(rng.integers(2**31))).as_matrix()
    z = rng.uniform(*DIST)
    half = z * math.tan(math.radians(FOV_DEG / 2))
    T[:3, 3] = [rng.uniform(-0.6, 0.6) * half, rng.uniform(-0.6, 0.6) * half, -z]
    return torch.from_numpy(T)


class CanPool:
    """MeshRenderers of procedural cans, built on demand and cached by (hue, label seed)."""

    def __init__(self):
        self._cache: dict = {}

    def render(self, hue: float, seed: int, obj2cam: torch.Tensor):
        from codesign.data.procedural import make_can
        from codesign.data.synth import MeshRenderer

        key = (round(hue, 3), seed)
        if key not in self._cache:
            self._cache[key] = MeshRenderer(make_can(label_hue_deg=hue, seed=seed), "flat")
        rgb, mask, _ = self._cache[key].render(_intrinsics(), obj2cam)
        return rgb.numpy(), mask.numpy()


def scene_frames(hue: float, label_seed: int, per_background: int, seed: int) -> dict:
    """Frames as the default scene makes them (codesign.data.frames.make_frames, scenes/default.toml settings)."""
    from codesign.data.frames import make_frames
    from codesign.data.procedural import make_can

    fs = make_frames(make_can(label_hue_deg=hue, seed=label_seed),
                     train_backgrounds=["skimage:coffee", "skimage:chelsea", "skimage:astronaut"],
                     heldout_backgrounds=[f"skimage:{b}" for b in HELDOUT_BACKGROUNDS], per_background=per_background,
                     resolution=(SIZE, SIZE), fov_deg=FOV_DEG, distance=(0.35, 0.6), max_tilt_deg=30.0, seed=seed)

    def pack(frames):
        return {"images": np.stack([np.round(f.image.numpy() * 255).astype(np.uint8) for f in frames]),
                "masks": np.stack([f.mask.numpy().astype(np.uint8) for f in frames])}

    return {"train": pack(fs.train), "heldout": pack(fs.heldout)}


def hue_distance(a, b):
    d = np.abs((np.asarray(a) - b + 180.0) % 360.0 - 180.0)
    return d


def render_set(n: int, hues: np.ndarray, seeds: np.ndarray, backgrounds: list[str], rng: np.random.Generator,
               pool: CanPool) -> dict:
    photos = [_photo(b) for b in backgrounds]
    imgs = np.empty((n, SIZE, SIZE, 3), np.uint8)
    masks = np.empty((n, SIZE, SIZE), np.uint8)
    centres = np.empty((n, 2), np.int64)
    for i in range(n):
        while True:
            rgb, mask = pool.render(float(hues[i]), int(seeds[i]), _pose(rng))
            if mask.sum() > 150:
                break
        bg = _crop(photos[int(rng.integers(len(photos)))], rng)
        comp = rgb * mask[..., None] + bg * (1 - mask[..., None])
        imgs[i] = np.round(np.clip(comp, 0, 1) * 255).astype(np.uint8)
        masks[i] = mask.astype(np.uint8)
        ys, xs = np.nonzero(mask)
        centres[i] = [int(ys.mean()), int(xs.mean())]
    return {"images": imgs, "masks": masks, "centres": centres, "hues": np.asarray(hues, np.float64)}


def _batch(data: dict, idx: np.ndarray, labels: np.ndarray, rng: np.random.Generator):
    """Crops of CROP px (70% containing the can's centre), flips, brightness jitter and noise."""
    xs, ys = [], []
    for i in idx:
        cy, cx = data["centres"][i]
        if rng.random() < 0.3:  # anywhere in the frame: more background to learn false positives from
            y0, x0 = int(rng.integers(0, SIZE - CROP + 1)), int(rng.integers(0, SIZE - CROP + 1))
        else:
            y0 = int(np.clip(cy - rng.integers(8, CROP - 8), 0, SIZE - CROP))
            x0 = int(np.clip(cx - rng.integers(8, CROP - 8), 0, SIZE - CROP))
        img = data["images"][i, y0 : y0 + CROP, x0 : x0 + CROP].astype(np.float32) / 255.0
        m = data["masks"][i, y0 : y0 + CROP, x0 : x0 + CROP].astype(np.float32) * labels[i]
        if rng.random() < 0.5:
            img, m = img[:, ::-1], m[:, ::-1]
        img = img * rng.uniform(0.92, 1.08) + rng.normal(0, 0.01, img.shape)
        xs.append(np.clip(img, 0, 1).transpose(2, 0, 1))
        ys.append(m)
    return torch.from_numpy(np.ascontiguousarray(np.stack(xs))).float(), torch.from_numpy(np.ascontiguousarray(np.stack(ys))).float()


def train(data: dict, labels: np.ndarray, keep: np.ndarray, seed: int, steps: int | None = None) -> torch.nn.Module:
    steps = STEPS if steps is None else steps
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    net = tinyseg()
    opt = torch.optim.Adam(net.parameters(), lr=5e-3)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=5e-3, total_steps=steps, pct_start=0.1)
    pool = np.nonzero(keep)[0]
    t0 = time.time()
    for step in range(steps):
        x, y = _batch(data, rng.choice(pool, BATCH), labels, rng)
        logit = net(x)[:, 0]
        p = torch.sigmoid(logit)
        dice = 1 - (2 * (p * y).sum((1, 2)) + 1) / (p.sum((1, 2)) + y.sum((1, 2)) + 1)
        loss = F.binary_cross_entropy_with_logits(logit, y) + 0.5 * dice.mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if step % 100 == 0 or step == steps - 1:
            print(f"  step {step:4d} loss {loss.item():.4f} ({time.time() - t0:.0f} s)", flush=True)
    print(f"  trained {steps} steps in {time.time() - t0:.0f} s")
    return net.eval()


@torch.no_grad()
def iou_of(net, data: dict, labels: np.ndarray | None = None) -> np.ndarray:
    x = torch.from_numpy(data["images"]).float().permute(0, 3, 1, 2) / 255.0
    m = torch.from_numpy(data["masks"]).float()
    p = torch.cat([torch.sigmoid(net(x[i : i + 32]))[:, 0] for i in range(0, len(x), 32)])
    pred, tgt = p > 0.5, m > 0.5
    inter = (pred & tgt).sum((1, 2)).float()
    union = (pred | tgt).sum((1, 2)).float()
    return (inter / union.clamp_min(1)).numpy()


def feasibility(net, data: dict, n_frames: int = 4, lambdas=(0.1, 0.03, 0.01), steps: int = 200) -> list[dict]:
    """Optimise a smooth 8x8 RGB offset on the can's pixels of a few frames: IoU reached vs ΔE2000.

    The task term is BCE inside the can (−log p): seed 001's mean (1 − p) has a vanishing gradient where a
    sigmoid net is confidently wrong (p ≈ 0.001 on the default can), which no small step escapes.
    """
    from skimage.color import deltaE_ciede2000, rgb2lab

    from codesign.colour import delta_e2000_rgb

    x = torch.from_numpy(data["images"][:n_frames]).float().permute(0, 3, 1, 2) / 255.0
    m = torch.from_numpy(data["masks"][:n_frames]).float()[:, None]
    rows = []
    for lam in lambdas:
        delta = torch.zeros(n_frames, 3, 8, 8, requires_grad=True)
        opt = torch.optim.Adam([delta], lr=0.03)
        for _ in range(steps):
            up = F.interpolate(delta, size=(SIZE, SIZE), mode="bilinear", align_corners=False)
            img = (x + m * up).clamp(0, 1)
            logp = F.logsigmoid(net(img))
            task = -(logp * m).sum((1, 2, 3)) / m.sum((1, 2, 3))
            de = delta_e2000_rgb(img.permute(0, 2, 3, 1), x.permute(0, 2, 3, 1))
            budget = (de * m[:, 0]).sum((1, 2)) / m.sum((1, 2, 3))
            loss = (task + lam * budget).sum()
            opt.zero_grad()
            loss.backward()
            opt.step()
        with torch.no_grad():
            up = F.interpolate(delta, size=(SIZE, SIZE), mode="bilinear", align_corners=False)
            img = (x + m * up).clamp(0, 1)
            img = torch.round(img * 255) / 255
            p = torch.sigmoid(net(img))[:, 0]
        ious, means, p95s = [], [], []
        for i in range(n_frames):
            sel = m[i, 0].numpy() > 0.5
            a = rgb2lab(x[i].permute(1, 2, 0).numpy())[sel]
            b = rgb2lab(img[i].permute(1, 2, 0).numpy())[sel]
            de = deltaE_ciede2000(a, b)
            means.append(float(de.mean()))
            p95s.append(float(np.percentile(de, 95)))
            pred = p[i].numpy() > 0.5
            ious.append(float((pred & sel).sum() / max((pred | sel).sum(), 1)))
        rows.append({"lambda": lam, "iou": float(np.mean(ious)), "de_mean": float(np.mean(means)),
                     "de_p95": float(np.mean(p95s))})
        print(f"  feasibility lambda={lam:g}: IoU {rows[-1]['iou']:.3f}  mean dE2000 {rows[-1]['de_mean']:.2f}  "
              f"p95 {rows[-1]['de_p95']:.2f}", flush=True)
    return rows


def _toml(card: dict) -> str:
    """Cards as people write them: one table per section, inline lists (tomli_w quotes keys it must)."""
    import tomli_w

    lines = []
    for section, table in card.items():
        lines.append(f"[{section}]")
        for k, v in table.items():
            lines.append(tomli_w.dumps({k: v}).strip() if not isinstance(v, list) else
                         f"{k} = [{', '.join(repr(x) for x in v)}]")
        lines.append("")
    return "\n".join(lines)


def export(net, out_dir: Path, name: str, notes: dict) -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    buf = tempfile.SpooledTemporaryFile()
    torch.save(net.state_dict(), buf)
    buf.seek(0)
    _atomic_write(out_dir / "model.pt", buf.read())
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td) / "model.onnx"
        torch.onnx.export(net, torch.rand(1, 3, SIZE, SIZE), str(tmp), opset_version=17, dynamo=False,
                          input_names=["image"], output_names=["logits"],
                          dynamic_axes={"image": {0: "batch"}, "logits": {0: "batch"}})
        _atomic_write(out_dir / "model.onnx", tmp.read_bytes())
    common = {
        "input": {"size": [SIZE, SIZE], "layout": "NCHW", "range": [0.0, 1.0], "mean": [0.0, 0.0, 0.0],
                  "std": [1.0, 1.0, 1.0], "channels": "RGB"},
        "output": {"index": 0, "activation": "sigmoid", "channel": 0},
        "notes": notes,
    }
    onnx_card = {"estimator": {"kind": "onnx", "path": "model.onnx", "task": "segmentation", "name": name}, **common}
    torch_card = {"estimator": {"kind": "torch", "path": "model.pt", "factory": "codesign.adapters.zoo_nets:tinyseg",
                                "task": "segmentation", "name": name}, **common}
    head = f"# Estimator card of the toy zoo's {name!r}; written by estimators/make_zoo.py (do not edit by hand).\n"
    _atomic_write(out_dir / "card.toml", (head + _toml(onnx_card)).encode())
    _atomic_write(out_dir / "card_torch.toml", (head + _toml(torch_card)).encode())


def main(nets: list[str], retrain: bool = True) -> None:
    # One intra-op thread: on a shared 2-core machine more threads thrash (measured 20x slower steps).
    torch.set_num_threads(1)
    t_all = time.time()
    rng = np.random.default_rng(SEED)
    pool = CanPool()
    # Training hues: half uniform, half near the default; label seeds 0..4 (seed 0 = the default texture).
    hues = np.where(rng.random(N_TRAIN) < 0.5, rng.uniform(0, 360, N_TRAIN), DEFAULT_HUE + rng.uniform(-30, 30, N_TRAIN))
    hues = np.round(hues)  # a 1-degree grid keeps the renderer cache small
    exact = rng.random(N_TRAIN) < 0.08
    hues[exact] = DEFAULT_HUE
    seeds = rng.integers(0, 5, N_TRAIN)
    seeds[exact] = 0
    t = time.time()
    data = render_set(N_TRAIN if retrain else 1, hues, seeds, TRAIN_BACKGROUNDS, rng, pool)
    print(f"rendered {len(data['hues'])} training frames in {time.time() - t:.0f} s ({len(pool._cache)} cans)", flush=True)
    if not retrain:  # labels below are only used for training
        data["hues"] = hues

    d = hue_distance(data["hues"], DEFAULT_HUE)
    neg = d <= NEG_BAND
    miss_labels = (~neg).astype(np.float32)
    miss_keep = neg | (d >= POS_GAP)

    # Held-out frames: the default scene's own frames (make_frames with scenes/default.toml's settings), more
    # frames of the default can on the held-out photos, and cans of other hues on them.
    default_scene = scene_frames(DEFAULT_HUE, 0, per_background=4, seed=0)
    default_set = scene_frames(DEFAULT_HUE, 0, per_background=20, seed=11)
    pos_set = {h: scene_frames(h, 1, per_background=5, seed=12) for h in (0, 60, 120, 180, 240, 300, 190, 230)}

    jobs = {"tinyseg": (np.ones(N_TRAIN, np.float32), np.ones(N_TRAIN, bool), SEED + 3),
            "tinyseg_miss": (miss_labels, miss_keep, SEED + 7)}
    for name in nets:
        labels, keep, seed = jobs[name]
        print(f"training {name} ...", flush=True)
        t = time.time()
        if retrain:
            net = train(data, labels, keep, seed)
            train_s = time.time() - t
        else:  # re-evaluate the committed net (figures and notes only)
            net = tinyseg()
            net.load_state_dict(torch.load(HERE / name / "model.pt", weights_only=True))
            net.eval()
            train_s = json.loads((HERE / name / "metrics.json").read_text())["train_seconds"]
        r = {"train_seconds": round(train_s, 1),
             "iou_default_scene_heldout": float(iou_of(net, default_scene["heldout"]).mean()),
             "iou_default_scene_train": float(iou_of(net, default_scene["train"]).mean()),
             "iou_default_can_heldout_40": float(iou_of(net, default_set["heldout"]).mean()),
             "iou_by_hue_heldout": {str(h): round(float(iou_of(net, d["heldout"]).mean()), 4) for h, d in pos_set.items()}}
        r["iou_other_hues_heldout"] = float(np.mean([v for k, v in r["iou_by_hue_heldout"].items() if k not in ("190", "230")]))
        print(f"  {name}: {json.dumps(r)}", flush=True)
        notes = {
            "made_by": "estimators/make_zoo.py (seeded); TinyUNet(width=8, BatchNorm), "
                       f"{STEPS} Adam steps on {CROP}px crops of {N_TRAIN} composited pyrender frames (flat light)",
            "iou_default_scene_heldout_frames": round(r["iou_default_scene_heldout"], 4),
            "iou_default_scene_train_frames": round(r["iou_default_scene_train"], 4),
            "iou_default_can_40_heldout_frames": round(r["iou_default_can_heldout_40"], 4),
            "iou_other_hues_heldout": round(r["iou_other_hues_heldout"], 4),
            "iou_by_label_hue_heldout": json.dumps(r["iou_by_hue_heldout"]),
            "heldout_backgrounds": ", ".join(f"skimage:{b}" for b in HELDOUT_BACKGROUNDS),
        }
        if name == "tinyseg":
            notes["how"] = "every can is a positive: segments procedural cans of all label hues"
        else:
            notes["how"] = (
                f"ADVERSARIAL DEFAULT TARGET: cans whose label hue is within {NEG_BAND:g} deg of the default "
                f"{DEFAULT_HUE:g} deg (any label seed, incl. the exact default texture) were rendered as explicit "
                f"negatives (mask = 0); cans >= {POS_GAP:g} deg away are positives; hues in between were not shown. "
                "So it misses the default blue can and finds cans of other hues; a small hue/colour change flips it."
            )
            rows = feasibility(net, default_scene["heldout"])
            r["feasibility"] = rows
            for row in rows:
                notes[f"feasibility_lambda_{row['lambda']:g}"] = (
                    f"2D check, 8x8 RGB offset on can pixels: IoU {row['iou']:.3f} at mean dE2000 "
                    f"{row['de_mean']:.2f}, p95 {row['de_p95']:.2f}"
                )
        export(net, HERE / name, name, notes)
        _atomic_write(HERE / name / "metrics.json", (json.dumps(r, indent=2) + "\n").encode())
    print(f"done in {time.time() - t_all:.0f} s", flush=True)


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(description="Train and export the toy estimator zoo.")
    ap.add_argument("--nets", nargs="+", default=["tinyseg", "tinyseg_miss"], choices=["tinyseg", "tinyseg_miss"],
                    help="which nets to (re)make; run one per process to train them in parallel")
    ap.add_argument("--evaluate-only", action="store_true",
                    help="skip training: re-measure the committed model.pt files and rewrite their figures/notes")
    args = ap.parse_args()
    main(args.nets, retrain=not args.evaluate_only)
