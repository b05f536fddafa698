"""Writes the four notebooks of this folder (no outputs stored): ``python notebooks/_build.py``.

Each notebook is a list of cells below; ``"md:"`` cells are Markdown, the rest code. Edit here, rerun, and
the ``.ipynb`` files are rewritten atomically.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import nbformat
from nbformat.v4 import new_code_cell, new_markdown_cell, new_notebook

HERE = Path(__file__).resolve().parent

SETUP = '''\
import os

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")  # headless pyrender; must precede its import
SMALL = os.environ.get("CODESIGN_NB_SMALL", "0") == "1"  # the tests set it: tiny sizes, seconds of compute
'''

# ------------------------------------------------------------------------------------------ 01 quickstart

NB01 = [
    '''md:# 01 · Quickstart: the smallest change that makes a frozen model succeed

The default scene needs nothing outside the package: a procedural soup can with a blue label, background
photos from scikit-image, and the toy estimator `zoo:tinyseg_miss`, a frozen segmentation net that was trained to
**miss** exactly this blue can. We

1. train a base NeRF of the can from synthesised views,
2. put the can into scene frames (background photos with a known object pose),
3. score the unperturbed can with the estimator on held-out frames,
4. optimise a zero-initialised perturbation field of the can's colour for a few steps,
5. score again and measure the size of the change (CIEDE2000 on object pixels).

Every step goes through the same functions and scene settings as `codesign optimize scenes/default.toml`
(`codesign.pipeline`: `load_scene`, `build_frames`, `views_matching_frames`, `scene_views`, `train_base`, ...),
so with the same settings the notebook gets the CLI's numbers. With `CODESIGN_NB_SMALL=1` (as the tests run it)
every size is tiny and the NeRF is barely trained, so the numbers only show that the pipeline runs; unset it for
the CLI's own settings (a few minutes on a CPU).''',
    SETUP + '''
import matplotlib.pyplot as plt
import torch

import codesign
from codesign.fields.perturbation import PerturbedField
from codesign.pipeline import scene_views, views_matching_frames
from codesign.render.renderer import RenderSettings, render_image

_ = torch.manual_seed(0)
if SMALL:
    overrides = {
        "views": {"count": 16, "resolution": [32, 32]},
        "train": {"max_seconds": 0.0, "steps": 40, "batch_rays": 512, "n_samples": 24},
        "frames": {"per_background": 1, "resolution": [64, 64]},
        "optimize": {"steps": 12, "batch_frames": 2, "jitter_variants": 1, "rays_per_step": 512},
    }
else:
    overrides = {}  # scenes/default.toml as `codesign optimize` reads it
scene = codesign.load_scene(codesign.DEFAULT_SCENE, overrides)
estimator = codesign.load_scene_estimator(scene)
frames = codesign.build_frames(scene)
# As the CLI does: enlarge the views when the frames see the object more finely ([views] match_frames).
scene, footprint = views_matching_frames(scene, frames.train + frames.heldout, quiet=True)
print(scene.cfg.views, scene.cfg.train, sep="\\n")''',
    '''md:## 1 · The base NeRF

`train_base` renders the object's views (pyrender) unless we hand them in; we render them with `scene_views`,
as `train_base` would (the scene's `[views]`: supersampling, size), to look at a held-out one afterwards.
Every `heldout_every`-th view is held out.''',
    '''views = scene_views(scene)
base, base_metrics = codesign.train_base(scene, None, quiet=True, views=views)
aabb = base.field.aabb if hasattr(base.field, "aabb") else scene.aabb
for key in ("base.train.steps", "base.heldout.psnr", "base.heldout.psnr_full", "timing.train_s"):
    print(f"{key:24s} {base_metrics[key]:.3f}")''',
    '''i = 0  # view 0 is held out (0 % heldout_every == 0)
with torch.no_grad():
    pred = render_image(base.field, views.intrinsics[i], views.c2w[i],
                        RenderSettings(near=0.0, far=1e6, aabb=aabb,
                                       background=torch.tensor(views.background, dtype=torch.float32),
                                       **base.renderer_kwargs()))
fig, ax = plt.subplots(1, 2, figsize=(6, 3))
ax[0].imshow(views.images[i].numpy()); ax[0].set_title("ground truth (held out)")
ax[1].imshow(pred["rgb"].clamp(0, 1).numpy()); ax[1].set_title("base NeRF")
for a in ax:
    a.axis("off")
plt.show()''',
    '''md:## 2 · Scene frames and the frozen estimator

Frames are background photos with the object's pose; the optimiser sees the train frames only, the scores
below are on held-out frames (other photos, other poses).''',
    '''train_frames = frames.train[: scene.cfg.optimize.max_train_frames or None]
print(f"{len(train_frames)} optimisation frames, {len(frames.heldout)} held-out frames")
print("estimator:", estimator.card.name, "| ONNX vs converted torch, max |diff|:", getattr(estimator, "parity", None))

before_img, before = codesign.heldout_scores(scene, base, aabb, frames.heldout, estimator)
print("held-out IoU before:", before["iou"].round(3), "mean", float(before["iou"].mean()))''',
    '''md:## 3 · Optimise the perturbation

A fresh perturbation field (exactly zero at the start) is optimised for the task loss plus the budget on its
size; only its colour changes, the geometry stays the base NeRF's.''',
    '''pert, opt_metrics, history = codesign.optimise_perturbation(scene, base, aabb, train_frames, estimator,
                                                           quiet=True, heldout=frames.heldout)
print({k: opt_metrics[k] for k in ("optimize.steps", "timing.optimize_s")})
print(f"loss {history[0]['loss']:.4f} at the first step -> {history[-1]['loss']:.4f} at the last")

after_img, after = codesign.heldout_scores(scene, base, aabb, frames.heldout, estimator,
                                           PerturbedField(base.field, pert))
masks = torch.stack([f.mask for f in frames.heldout])
change = codesign.change_size(before_img, after_img, masks)
print("held-out IoU after: ", after["iou"].round(3), "mean", float(after["iou"].mean()))
print(f"mean ΔE2000 {change['change.delta_e2000.mean']:.2f}, p95 {change['change.delta_e2000.p95']:.2f}")''',
    '''n = len(frames.heldout)
fig, ax = plt.subplots(n, 4, figsize=(10, 2.6 * n), squeeze=False)
for k in range(n):
    for j, (img, title) in enumerate([(before_img[k], "before"), (before["prob"][k], "estimator before"),
                                      (after_img[k], "after"), (after["prob"][k], "estimator after")]):
        ax[k, j].imshow(img.clamp(0, 1).numpy(), cmap=None if img.ndim == 3 else "magma", vmin=0, vmax=1)
        ax[k, j].set_title(title)
        ax[k, j].axis("off")
plt.tight_layout()
plt.show()''',
    '''md:The whole run, with the bake into the mesh texture, the Mitsuba cross-check and an HTML report, is one call
(or `codesign optimize scenes/default.toml --out runs/demo` on the command line):

```python
report = codesign.run_optimize(codesign.DEFAULT_SCENE, out="runs/demo")
```''',
]

# ------------------------------------------------------------------------------------- 02 bring your own

NB02 = [
    '''md:# 02 · Bring your own ONNX model

Any frozen network can be the task model: export it to ONNX, write a small **estimator card** (TOML) next to it
that says how to feed it and how to read it, and `load_estimator(card)` gives a module that takes sRGB images
(B, 3, H, W) in [0, 1] at any size and returns the target's probability (B, H, W) — with gradients, because
the ONNX graph is converted to torch (onnx2torch) and checked against onnxruntime at load.''',
    SETUP + '''
import tempfile
import warnings
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import onnxruntime
import torch
from skimage import data as skdata
from torch import nn

from codesign.adapters.card import load_card
from codesign.adapters.preprocessing import preprocess
from codesign.adapters.registry import load_estimator

SIZE = 64 if SMALL else 128  # the network's fixed input size [W, H]
_ = torch.manual_seed(0)''',
    '''md:## 1 · A tiny segmentation net, exported to ONNX

Untrained is fine for the plumbing. It takes ImageNet-normalised 0..255 input and gives 2-class logits
(background, object); the card will say so. Export with the TorchScript exporter at opset 17, the newest opset
onnx2torch 1.5.15 converts completely (newer graphs are repaired on load, see `codesign.adapters.onnx`).''',
    '''class TinySeg(nn.Module):
    def __init__(self, c: int = 8):
        super().__init__()
        self.enc = nn.Sequential(nn.Conv2d(3, c, 3, padding=1), nn.BatchNorm2d(c), nn.ReLU())
        self.down = nn.Sequential(nn.MaxPool2d(2), nn.Conv2d(c, 2 * c, 3, padding=1), nn.ReLU())
        self.up = nn.Upsample(scale_factor=2, mode="bilinear", align_corners=False)
        self.head = nn.Conv2d(3 * c, 2, 1)

    def forward(self, x):
        a = self.enc(x)
        return self.head(torch.cat([a, self.up(self.down(a))], 1))


net = TinySeg().eval()
work = Path(tempfile.mkdtemp(prefix="codesign_nb02_"))
onnx_path = work / "model.onnx"
with warnings.catch_warnings():  # torch >= 2.9 calls the TorchScript exporter "legacy"; it is the one we want
    warnings.simplefilter("ignore", DeprecationWarning)
    torch.onnx.export(net, torch.rand(1, 3, SIZE, SIZE), str(onnx_path), opset_version=17, dynamo=False,
                      input_names=["image"], output_names=["logits"],
                      dynamic_axes={"image": {0: "batch"}, "logits": {0: "batch"}})
print(onnx_path, onnx_path.stat().st_size, "bytes")''',
    '''md:## 2 · The estimator card

Paths in a card are relative to the card's folder. `range` maps sRGB 0..1 to the network's values, then `mean`
and `std` normalise (in range units); `[output]` picks the graph output by name, the activation, and the target
channel.''',
    '''CARD = f"""\\
[estimator]
kind = "onnx"
path = "model.onnx"
task = "segmentation"
name = "my_tinyseg"
parity_tol = 1e-4

[input]
size = [{SIZE}, {SIZE}]
layout = "NCHW"
range = [0.0, 255.0]
mean = [123.7, 116.3, 103.5]
std = [58.4, 57.1, 57.4]
channels = "RGB"

[output]
name = "logits"
activation = "softmax"
channel = 1

[notes]
how = "untrained TinySeg from notebook 02"
"""
card_path = work / "card.toml"
card_path.write_text(CARD)
card = load_card(card_path)
print(card.input, card.output, sep="\\n")''',
    '''md:## 3 · Load it; parity of ONNX and the converted module

`load_estimator` repairs the graph if needed, converts it and compares onnxruntime with the converted module on
a probe input (`estimator.parity`); above `parity_tol` it refuses to load. Below we also run all three — the
original torch net, onnxruntime and the converted module — on the same real photo.''',
    '''estimator = load_estimator(card_path)
print("parity at load (max |onnxruntime - converted|):", estimator.parity)
print("graph repairs:", estimator.repairs)

photo = torch.from_numpy(skdata.chelsea()).float().div(255).permute(2, 0, 1)[None]  # (1, 3, H, W) sRGB
photo = torch.nn.functional.interpolate(photo, size=(SIZE, SIZE), mode="area")
x = preprocess(photo, card.input)  # what the network sees
session = onnxruntime.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
ort_logits = torch.from_numpy(session.run(None, {"image": x.numpy()})[0])
with torch.no_grad():
    torch_logits = net(x)
    converted_logits = estimator.net(x)
    prob = estimator(photo)[0]
print(f"max |onnxruntime - converted|: {(ort_logits - converted_logits).abs().max():.2e}")
print(f"max |torch net   - converted|: {(torch_logits - converted_logits).abs().max():.2e}")
print(f"estimator(photo) == softmax(onnxruntime)[channel 1]: "
      f"{torch.allclose(prob, ort_logits.softmax(1)[0, 1], atol=1e-5)}")''',
    '''md:## 4 · Gradients flow to the input image

That is what the co-design loop needs: d(mean object probability)/d(pixel) at any input size (the adapter
resizes to the card's size differentiably).''',
    '''image = torch.from_numpy(skdata.coffee()).float().div(255).permute(2, 0, 1)[None]
image = torch.nn.functional.interpolate(image, scale_factor=0.25 if SMALL else 0.5, mode="area")
image.requires_grad_(True)
p = estimator(image)  # (1, H, W) at the input's size
p.mean().backward()
g = image.grad[0].abs().sum(0)
print("input", tuple(image.shape), "-> output", tuple(p.shape), "| grad finite:", bool(torch.isfinite(g).all()),
      "| mean |grad|:", float(g.mean()))
fig, ax = plt.subplots(1, 3, figsize=(10, 3))
ax[0].imshow(image[0].detach().permute(1, 2, 0).numpy()); ax[0].set_title("input")
ax[1].imshow(p[0].detach().numpy(), cmap="magma", vmin=0, vmax=1); ax[1].set_title("p(object)")
ax[2].imshow(g.numpy(), cmap="viridis"); ax[2].set_title("|d mean p / d pixel|")
for a in ax:
    a.axis("off")
plt.show()''',
    '''md:## 5 · Card mistakes give one clear line

Each mistake below names the card file, the key and what to fix.''',
    '''mistakes = {
    "typo in a layout": CARD.replace('layout = "NCHW"', 'layout = "NHCW"'),
    "wrong model file": CARD.replace('path = "model.onnx"', 'path = "modle.onnx"'),
    "wrong input size": CARD.replace(f"size = [{SIZE}, {SIZE}]", "size = [100, 100]"),
    "unknown key": CARD.replace("channel = 1", "chanel = 1"),
}
bad = work / "bad_card.toml"
for what, text in mistakes.items():
    bad.write_text(text)
    try:
        load_estimator(bad)
    except (ValueError, FileNotFoundError) as e:
        print(f"{what:18s} -> {type(e).__name__}: {str(e).splitlines()[0][:220]}")
    else:
        raise AssertionError(f"{what}: the card loaded without an error")''',
    '''import shutil

shutil.rmtree(work)  # the model and cards were written to a scratch folder; keep it if you want to reuse them''',
]

# -------------------------------------------------------------------------------------- 03 mitsuba check

NB03 = [
    '''md:# 03 · Mitsuba cross-check of a texture change

The co-design works on NeRF renders; the cross-check asks whether a texture change still matters when the
mesh is rendered physically based (Mitsuba 3) under other lights. Here the "change" is simply a hue shift of
the can's label (in a real run it is the baked perturbation, see `codesign.bake`). The can, its held-out frames
and the estimator (the bundled `zoo:tinyseg_miss`) are the default scene's, read through the CLI's config path
(`codesign.pipeline.load_scene`, `build_frames`, `load_scene_estimator`).''',
    SETUP + '''
import matplotlib.pyplot as plt
import torch

import codesign
from codesign.crosscheck import compare
from codesign.crosscheck.mitsuba import LIGHTS, available_variant, mitsuba_scene, render
from codesign.data.procedural import DEFAULT_LABEL_HUE_DEG, make_can

SPP = 4 if SMALL else 64
overrides = {"frames": {"resolution": [64, 64], "per_background": 1}} if SMALL else {}
scene = codesign.load_scene(codesign.DEFAULT_SCENE, overrides)
print("Mitsuba variant:", available_variant())  # llvm_ad_rgb with LLVM >= 19, else scalar_rgb''',
    '''md:## 1 · The can, a hue-shifted texture and a frame''',
    '''mesh = scene.mesh  # procedural:can, label hue 210 degrees: the blue default
texture_before = mesh.visual.material.image
size = texture_before.size[0]
texture_after = make_can(label_hue_deg=DEFAULT_LABEL_HUE_DEG + 40.0, texture_size=size).visual.material.image
frames = codesign.build_frames(scene).heldout
if SMALL:
    frames = frames[:1]
fig, ax = plt.subplots(1, 3, figsize=(9, 3))
ax[0].imshow(texture_before); ax[0].set_title("texture before")
ax[1].imshow(texture_after); ax[1].set_title("texture after (hue +40°)")
ax[2].imshow(frames[0].image.numpy()); ax[2].set_title(f"frame {frames[0].name} (pyrender)")
for a in ax:
    a.axis("off")
plt.show()''',
    '''md:## 2 · Mitsuba renders under the named lights, composited over the photo

`render` returns sRGB colour and alpha; `compare.composite` puts it over the frame's background the way the
NeRF composites are made.''',
    '''f = frames[0]
fig, ax = plt.subplots(2, len(LIGHTS), figsize=(2.6 * len(LIGHTS), 5.4))
for j, light in enumerate(LIGHTS):
    for r, tex in enumerate((texture_before, texture_after)):
        rgb, alpha = render(mitsuba_scene(mesh, tex, f.K, f.obj2cam, light=light, spp=SPP), seed=0)
        ax[r, j].imshow(compare.composite(rgb, alpha, f.background).numpy())
        ax[r, j].set_title(f"{light} · {'before' if r == 0 else 'after'}", fontsize=9)
        ax[r, j].axis("off")
plt.tight_layout()
plt.show()''',
    '''md:## 3 · The cross-check: estimator IoU per light, before and after

Before and after share their Monte Carlo seeds, so the gain is not blurred by render noise. With `nerf_gain`
(the gain measured on NeRF composites in a co-design run) it also reports the transfer ratio.''',
    '''estimator = codesign.load_scene_estimator(scene)
lights = LIGHTS
metrics = compare.crosscheck(frames, mesh, texture_before, texture_after, estimator,
                             renders=compare.CrosscheckRenders(lights=lights, spp=SPP, seed=0))
print(f"{'light':18s}{'IoU before':>12s}{'IoU after':>12s}{'gain':>9s}")
for light in (*lights, "mean"):
    m = {k: metrics[f"crosscheck.{light}.{k}"] for k in ("before.iou", "after.iou", "gain")}
    print(f"{light:18s}{m['before.iou']:12.3f}{m['after.iou']:12.3f}{m['gain']:+9.3f}")''',
]

# ---------------------------------------------------------------------------------------- 04 pose plug-in

NB04 = [
    '''md:# 04 · Pose refinement plug-in (BARF style)

When the capture poses are noisy, a zero-initialised se(3) correction per camera (`PoseRefiner`) is trained
jointly with the field; BARF's coarse-to-fine window on the positional encoding (`CoarseToFine`) keeps the
pose gradients pointing the right way early on. Errors are measured after a similarity (Procrustes) alignment
(`pose_metrics`), as BARF and UP-NeRF do.

With `CODESIGN_NB_SMALL=1` the run is a few hundred steps on tiny images: it shows the plumbing, not
convergence — at that size the poses get *worse* (see section 4). `benchmarks/bench_pose.py` has the full
protocol and the commands behind the README's pose figures.''',
    SETUP + '''
import math

import matplotlib.pyplot as plt
import numpy as np
import torch

import codesign
from codesign.fields.nerf_mlp import NerfEncoding, NerfLayers, NerfMLP
from codesign.geometry.align import align_cameras, pose_errors
from codesign.geometry.lie import se3_exp
from codesign.optim.train import OccupancySettings, RaySettings, TrainHooks, TrainOutput, TrainSchedule, train_field
from codesign.pipeline import scene_views
from codesign.pose import CoarseToFine, PoseRefiner, c2f_rho, heldout_psnr, pose_metrics

if SMALL:
    N_VIEWS, RES, STEPS, BATCH, SAMPLES, WIDTH = 10, 24, 300, 256, 16, 32
else:
    N_VIEWS, RES, STEPS, BATCH, SAMPLES, WIDTH = 24, 64, 3000, 1024, 48, 64
DISTANCE = 0.3  # camera distance from the can's centre (metres)
NOISE_ROT = 0.05  # rad (about 3 degrees) per rotation component
NOISE_T = 0.004  # metres per translation component (the can is 0.1 m tall, cameras 0.3 m away)
_ = torch.manual_seed(0)''',
    '''md:## 1 · A tiny dataset with noisy camera poses

The default scene's views (its `[views]` settings, supersampling included, through `scene_views` as
`codesign train` renders them), fewer and smaller.''',
    '''scene = codesign.load_scene(codesign.DEFAULT_SCENE,
                            {"views": {"count": N_VIEWS, "resolution": [RES, RES], "distance": DISTANCE}})
mesh = scene.mesh
views = scene_views(scene)
true_c2w = views.c2w.clone()
g = torch.Generator().manual_seed(1)
xi = torch.cat([torch.randn(N_VIEWS, 3, generator=g) * NOISE_T, torch.randn(N_VIEWS, 3, generator=g) * NOISE_ROT], -1)
noisy_c2w = true_c2w @ se3_exp(xi.to(true_c2w.dtype))  # c2w' = c2w exp(xi), in each camera's own axes
noisy = views.subset(list(range(N_VIEWS)))
noisy.c2w = noisy_c2w
object_size = float(np.linalg.norm(mesh.extents))  # translation errors in units of the can's box diagonal
before = pose_metrics(noisy_c2w, true_c2w, object_size=object_size)
print(f"before: rotation {before.rot_mean_deg:.2f} deg, translation {100 * before.trans_mean:.2f} % of the object size")''',
    '''md:## 2 · Joint field + pose training

The refiner rotates each camera about the object's centre (`pivot`), which decouples "turn" from "shift" for
object-centric captures, and `translation_scale` (the camera distance) puts shifts on the scale of turns. Its
parameter group goes to `train_field` next to the field's, and the refiner is
the `ray_transform` that corrects every ray before it is rendered.''',
    '''centre = 0.5 * (views.aabb[0] + views.aabb[1])
# translation_scale: metres per unit of the translation parameters, so one Adam rate suits turns and shifts
refiner = PoseRefiner(N_VIEWS, mode="camera", poses=noisy_c2w, pivot=centre, translation_scale=DISTANCE)
assert not refiner.delta.detach().any()  # zero-initialised: step 0 renders the given poses
field = NerfMLP(aabb=views.aabb, layers=NerfLayers(width=WIDTH, n_layers=4, skips=(1,), feature_dim=WIDTH,
                                                 color_width=WIDTH // 2), encoding=NerfEncoding(c2f=True))
c2f = CoarseToFine(field)  # rho: 0 -> L between 10 % and 50 % of training
result = train_field(field, noisy, TrainSchedule(steps=STEPS, lr=1e-3, seed=0),
                     sampling=RaySettings(batch_rays=BATCH, n_samples=SAMPLES), occupancy=OccupancySettings(enabled=False),
                     hooks=TrainHooks(callbacks=[c2f], ray_transform=refiner,
                                      extra_param_groups=[refiner.param_group(1e-3)]),
                     output=TrainOutput(progress=False))
refined_c2w = refiner.corrected_poses().detach()
after = pose_metrics(refined_c2w, true_c2w, object_size=object_size)
print(f"{result.steps} steps in {result.elapsed:.1f} s, last batch PSNR {result.psnr:.2f} dB")
print(f"{'':8s}{'rot mean (deg)':>16s}{'rot median':>12s}{'trans mean (%)':>16s}{'trans median':>14s}")
for name, m in (("before", before), ("after", after)):
    print(f"{name:8s}{m.rot_mean_deg:16.3f}{m.rot_median_deg:12.3f}{100 * m.trans_mean:16.3f}{100 * m.trans_median:14.3f}")''',
    '''md:## 3 · Per-camera errors and the coarse-to-fine window''',
    '''def per_camera(est):
    aligned, _ = align_cameras(est.double(), true_c2w.double(), with_scale=True)
    rot, trans = pose_errors(aligned, true_c2w.double())
    return rot.numpy(), 100 * trans.numpy() / object_size


rot0, tr0 = per_camera(noisy_c2w)
rot1, tr1 = per_camera(refined_c2w)
idx = np.arange(N_VIEWS)
fig, ax = plt.subplots(1, 3, figsize=(12, 3))
ax[0].bar(idx - 0.2, rot0, 0.4, label="noisy"); ax[0].bar(idx + 0.2, rot1, 0.4, label="refined")
ax[0].set_title("rotation error (deg)"); ax[0].legend()
ax[1].bar(idx - 0.2, tr0, 0.4); ax[1].bar(idx + 0.2, tr1, 0.4); ax[1].set_title("translation error (% object size)")
p = np.linspace(0, 1, 101)
ax[2].plot(p, [c2f_rho(x, 10) for x in p]); ax[2].set_title("c2f window rho vs progress (L = 10)")
ax[2].set_xlabel("training progress")
plt.tight_layout()
plt.show()''',
    '''md:## 4 · Photometric fit at the given and the refined poses

The optimiser's objective is the photometric error, not the pose error. When the refined poses fit the images
better than the given ones (higher PSNR with the same field) while the pose errors grow, the cameras drift along
directions the images hardly constrain (a can is nearly symmetric about its axis; tiny images blur the texture
that pins the rotation down). When both get worse, the run is too short for the field to fit, or the pose
learning rate is too high for the scene's scale. The small run of the tests is in the second case.''',
    '''render_kw = {k: v for k, v in result.render_kwargs.items() if k != "ndc"}
psnr_noisy = heldout_psnr(field, views, noisy_c2w, render_kw=render_kw)
psnr_refined = heldout_psnr(field, views, refined_c2w, render_kw=render_kw)
print(f"PSNR of the jointly trained field on its training images: at the noisy poses {np.mean(psnr_noisy):.2f} dB, "
      f"at the refined poses {np.mean(psnr_refined):.2f} dB")''',
]


def _notebook(cells: list[str]) -> nbformat.NotebookNode:
    nb = new_notebook()
    nb.cells = [new_markdown_cell(c[3:]) if c.startswith("md:") else new_code_cell(c) for c in cells]
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    nb.metadata["language_info"] = {"name": "python"}
    return nb


def main() -> None:
    for name, cells in (("01_quickstart", NB01), ("02_bring_your_own_onnx", NB02),
                        ("03_mitsuba_crosscheck", NB03), ("04_pose_refinement", NB04)):
        nb = _notebook(cells)
        nbformat.validate(nb)
        path = HERE / f"{name}.ipynb"
        fd, tmp = tempfile.mkstemp(dir=HERE, suffix=".tmp")
        with os.fdopen(fd, "w") as fh:
            nbformat.write(nb, fh)
        os.chmod(tmp, 0o644)  # mkstemp makes it private
        os.replace(tmp, path)
        print(path, path.stat().st_size, "bytes")


if __name__ == "__main__":
    main()
