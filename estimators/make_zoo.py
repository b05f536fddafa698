"""Train and export the toy estimator zoo: ``tinyseg``, ``tinyseg_miss`` (the default co-design target) and
``tinydet_miss`` (a box detector that misses the default can the same way).

Run ``python estimators/make_zoo.py`` (``make estimators``; ``--evaluate-only`` re-measures the committed nets);
it is seeded and rewrites, for each net,
``estimators/NAME/{model.onnx (opset 17), model.pt (state dict), card.toml (onnx), card_torch.toml, metrics.json}``.

Data: a fixed pool of pyrender views of procedural cans (:func:`codesign.data.procedural.make_can`, a few label
hues x label seeds, ``lighting="flat"``, 128x128 frames with a 50° field of view, 0.3–0.65 m away), recoloured
on the fly to any label hue (:func:`rotate_hue`) and composited on random crops of every scikit-image photo but
the default scene's held-out ones (``stereo_motorcycle``, ``rocket``), whose hues are also rotated at random, or
on procedural colour fields; 15 % of the frames hold no can. The nets see the full 128x128 frames.

``--lit`` (an experiment; the committed nets are made without it) trains under varied light: half the pool views
rendered with ``supersample=4`` (the texture's pixel average in linear light), and each recoloured can lit
(:func:`sample_light`, :func:`relight_batch`: half the flat light, else a random ambient level and colour and one
or two directional lights of 3000–9000 K from the camera's side, diffuse shading with normals from the depth
map), 1000 / 1500 steps.  Measured (three light distributions, from ambient >= 0.04 to >= 0.2): the miss net then
misses the default can under every cross-check light (IoU <= 0.002 under ``EVAL_LIGHTS``) and finds a hue-240
can under the warm key light at 0.58 (flat-trained: 0.44 in the Mitsuba cross-check), but on the held-out
photos it fires on the shaded red tank and chrome of the motorcycle (545-715 false-positive pixels per frame
against 11-49) and its held-out IoU on other hues drops from 0.88 to 0.61-0.65; the 12° label-hue shift that
flips the flat-trained net to 0.84 reaches only 0.56-0.66.  TinySegNet (41 k parameters) cannot hold both
with this data, so the committed nets stay flat-trained.

After training the script measures IoU on held-out frames (flat, and relit with the Mitsuba cross-check's lights
approximated as directional lights, :data:`EVAL_LIGHTS`, which training never uses) and runs a 2D feasibility
check for the miss net: a
smooth low-resolution colour offset on the can's pixels is optimised per frame for the task loss under a
ΔE2000 penalty, and the IoU reached is reported against the change's mean/p95 ΔE2000 (skimage). The figures
go into each card's ``[notes]`` and ``metrics.json``.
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
DIST = (0.3, 0.65)  # the default scene uses 0.35-0.6 m; a little wider for robustness
DEFAULT_HUE = 210.0
NEG_BAND = 4.0  # tinyseg_miss: label hues within this many degrees of DEFAULT_HUE are negatives
POS_GAP = 7.0  # ... hues at least this far away are positives (in between: the can's pixels carry no loss)
HELDOUT_BACKGROUNDS = ["stereo_motorcycle", "rocket"]
POOL_HUES = (210.0, 30.0, 100.0, 160.0, 280.0, 330.0)  # label hues actually rendered (others: by hue rotation)
POOL_SEEDS = (0, 1, 2, 3, 4)  # label seeds (seed 0 at hue 210 = the default scene's exact texture)
N_POOL = 480  # pre-rendered can views, composited on the fly
STEPS = {"tinyseg": 600, "tinyseg_miss": 800, "tinydet_miss": 800}  # --lit: 1000 / 1500  # the miss net needs a sharp hue boundary, under any light
BATCH = 12
SEED = 0
P_EMPTY = 0.15  # share of training frames without a can
P_PROCEDURAL = 0.12  # share of procedural backgrounds
N_BANK = 1200  # background crops made once per training run
LIT_TRAINING = False  # --lit: train under varied light (an experiment, see the module docs; off for the committed nets)
P_FLAT = 0.5  # --lit: share of training cans shown under the flat (unlit) light; the rest under random lights
P_SUPERSAMPLE = 0.5  # --lit: share of pool views whose colour is a 4x linear-light supersample (sharper texture)
# Lights for the figures only (never for training, which draws random lights): the Mitsuba cross-check's named
# lights (codesign.crosscheck.mitsuba) approximated as directional lights; direction toward the light in
# OpenGL camera axes, colour of a black body at kelvin scaled to a brightest channel of ``weight``.
EVAL_LIGHTS = {
    "dim": {"ambient": 0.3, "lights": []},
    "key_warm": {"ambient": 0.12, "lights": [{"direction": [-0.55, 0.6, 0.6], "kelvin": 3200.0, "weight": 0.9}]},
    "two_lights_cool": {"ambient": 0.06, "lights": [{"direction": [0.7, 0.35, 0.6], "kelvin": 6500.0, "weight": 0.6},
                                                    {"direction": [-0.6, -0.45, 0.5], "kelvin": 9000.0, "weight": 0.45}]},
}


def _atomic_write(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(tmp, 0o644)
    os.replace(tmp, path)


def train_backgrounds() -> list[str]:
    """Every photo of :data:`codesign.data.backgrounds.SKIMAGE_BACKGROUNDS` but the default held-out ones."""
    from codesign.data.backgrounds import SKIMAGE_BACKGROUNDS

    return [b for b in SKIMAGE_BACKGROUNDS if b not in HELDOUT_BACKGROUNDS]


def _photo(name: str) -> torch.Tensor:
    """A scikit-image sample photo as float32 (3, H, W) in [0, 1] (grey photos repeated to 3 channels)."""
    import skimage.data

    img = getattr(skimage.data, name)()
    if isinstance(img, tuple):  # stereo pairs: the left image
        img = img[0]
    img = np.asarray(img)
    if img.dtype == bool:
        img = img.astype(np.uint8) * 255
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, -1)
    img = img[..., :3].astype(np.float32) / 255.0
    return torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1).contiguous()


def _crop(photo: torch.Tensor, rng: np.random.Generator) -> torch.Tensor:
    """A random square crop of a (3, H, W) photo resized to (3, SIZE, SIZE): 40 % the centred full short side
    (as the scenes' backgrounds are), else a fifth to the full short side anywhere; random flips."""
    h, w = photo.shape[-2:]
    if rng.random() < 0.4:
        side = min(h, w)
        y, x = (h - side) // 2, (w - side) // 2
    else:
        side = max(int(rng.uniform(0.2, 1.0) * min(h, w)), 16)
        y, x = int(rng.integers(0, h - side + 1)), int(rng.integers(0, w - side + 1))
    out = F.interpolate(photo[None, :, y : y + side, x : x + side], size=(SIZE, SIZE), mode="bilinear",
                        align_corners=False, antialias=True)[0]
    if rng.random() < 0.5:
        out = out.flip(-1)
    if rng.random() < 0.15:
        out = out.flip(-2)
    return out


def _procedural_background(rng: np.random.Generator) -> torch.Tensor:
    """(3, SIZE, SIZE) smooth random colour field, sometimes striped, plus noise: backgrounds unlike any photo."""
    g = torch.Generator().manual_seed(int(rng.integers(2**31)))
    res = int(rng.choice([2, 4, 8, 16]))
    field = F.interpolate(torch.rand(1, 3, res, res, generator=g), size=(SIZE, SIZE), mode="bicubic",
                          align_corners=False)[0]
    if rng.random() < 0.3:
        yy = torch.arange(SIZE, dtype=torch.float32)[:, None] * float(rng.uniform(0.1, 0.8))
        xx = torch.arange(SIZE, dtype=torch.float32)[None, :] * float(rng.uniform(-0.8, 0.8))
        field = field * (0.75 + 0.25 * torch.sin(yy + xx))
    field = field + float(rng.uniform(0.0, 0.08)) * torch.randn(3, SIZE, SIZE, generator=g)
    return field.clamp(0, 1)


def _intrinsics():
    from codesign.geometry.camera import Intrinsics

    f = 0.5 * SIZE / math.tan(math.radians(FOV_DEG / 2))
    return Intrinsics(fx=f, fy=f, cx=SIZE / 2, cy=SIZE / 2, width=SIZE, height=SIZE)


def _pose(rng: np.random.Generator, bounds: np.ndarray) -> torch.Tensor:
    """Object-to-camera (OpenGL axes): 75 % upright-ish as the scenes sample them (tilt <= 40°), 25 % a uniformly
    random rotation with the centre inside the middle 60 % of the frame."""
    from scipy.spatial.transform import Rotation

    from codesign.data.frames import sample_object_pose

    if rng.random() < 0.75:
        return sample_object_pose(_intrinsics(), bounds, rng, distance=DIST, max_tilt_deg=40.0)
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=int(rng.integers(2**31))).as_matrix()
    z = rng.uniform(*DIST)
    half = z * math.tan(math.radians(FOV_DEG / 2))
    T[:3, 3] = [rng.uniform(-0.6, 0.6) * half, rng.uniform(-0.6, 0.6) * half, -z]
    return torch.from_numpy(T)


def render_pool(n: int, rng: np.random.Generator) -> dict:
    """``n`` pyrender views of procedural cans at random poses: every 4th the default texture (hue 210, seed 0),
    the rest cycling through POOL_HUES x POOL_SEEDS.

    Returns rgb (n, SIZE, SIZE, 3) uint8 (unlit texture colour; a ``P_SUPERSAMPLE`` share of the views is
    rendered with ``supersample=4``, the texture's true pixel average in linear light, as a physically based
    renderer or a camera sees it, the rest with GL's mip-mapped MSAA, as the scenes' views are), mask
    (n, SIZE, SIZE) uint8, normals (n, SIZE, SIZE, 3) int8 (camera-space unit normals x 127, from the depth
    map, for relighting), hue (n,) the rendered label hue and seed (n,) the label seed.
    """
    from codesign.data.procedural import make_can
    from codesign.data.synth import MeshRenderer, normals_from_depth

    cans = [(h, s) for h in POOL_HUES for s in POOL_SEEDS]
    renderers: dict = {}
    rgbs = np.empty((n, SIZE, SIZE, 3), np.uint8)
    masks = np.empty((n, SIZE, SIZE), np.uint8)
    normals = np.empty((n, SIZE, SIZE, 3), np.int8)
    hues, seeds = np.empty(n), np.empty(n, np.int64)
    for i in range(n):
        h, s = (DEFAULT_HUE, 0) if i % 4 == 0 else cans[(i - i // 4 - 1) % len(cans)]
        if (h, s) not in renderers:
            mesh = make_can(label_hue_deg=h, seed=s)
            renderers[(h, s)] = (MeshRenderer(mesh, "flat"), np.asarray(mesh.bounds, dtype=np.float64))
        renderer, bounds = renderers[(h, s)]
        ss = 4 if LIT_TRAINING and rng.random() < P_SUPERSAMPLE else 1
        while True:
            rgb, mask, depth = renderer.render_numpy(_intrinsics(), _pose(rng, bounds), supersample=ss)
            if mask.sum() > 150:
                break
        rgbs[i] = np.round(np.clip(rgb, 0, 1) * 255).astype(np.uint8)
        masks[i] = mask.astype(np.uint8)
        normals[i] = np.round(normals_from_depth(depth, mask, _intrinsics()) * 127).astype(np.int8)
        hues[i], seeds[i] = h, s
    return {"rgb": rgbs, "mask": masks, "normals": normals, "hue": hues, "seed": seeds}


def _light_colour(kelvin: float, weight: float) -> np.ndarray:
    """Linear RGB of a black body at ``kelvin`` scaled so its brightest channel is ``weight``."""
    from codesign.colour import blackbody_rgb

    c = np.asarray(blackbody_rgb(kelvin))
    return c / c.max() * weight


def sample_light(rng: np.random.Generator) -> tuple[np.ndarray, list[tuple[np.ndarray, np.ndarray]]] | None:
    """A random light for one training can: None (flat, share ``P_FLAT``) or (ambient (3,), [(direction (3,),
    colour (3,))]) in linear RGB.

    Ambient 0.2-0.9 (log-uniform) of a 4500-12000 K sky colour; a key light (3000-9000 K, 0.3-0.9) from a
    random direction in front of the object (camera side, any azimuth and elevation) and, 40 % of the time, a
    fill light (0.1-0.4) from another.  (Harder lights -- ambient down to 0.04 or 0.1, keys to 1.3, 2500-10000 K,
    70 % or 65 % of the cans lit -- made the nets fire on the shaded red tank and chrome of the held-out
    motorcycle photo: 345-715 false-positive pixels per frame against 11-54, held-out IoU of other hues 0.61-0.64
    against 0.88.)  This covers dim rooms, tungsten and daylight keys, and hard shadows
    without copying any one of the cross-check's lights.
    """
    if rng.random() < P_FLAT:
        return None
    ambient = _light_colour(float(rng.uniform(4500.0, 12000.0)), float(np.exp(rng.uniform(np.log(0.2), np.log(0.9)))))
    lights = []
    for k in range(1 if rng.random() < 0.6 else 2):
        d = rng.normal(size=3)
        d[2] = abs(d[2]) + 0.2
        weight = float(rng.uniform(0.3, 0.9)) if k == 0 else float(rng.uniform(0.1, 0.4))
        lights.append((d / np.linalg.norm(d), _light_colour(float(rng.uniform(3000.0, 9000.0)), weight)))
    return ambient, lights


def relight_batch(rgb: torch.Tensor, normals: torch.Tensor, light) -> torch.Tensor:
    """Diffuse shading of one flat sRGB can image (3, H, W) with camera-space normals (3, H, W) under ``light``
    (see :func:`sample_light`; None returns ``rgb``): the torch twin of :func:`codesign.data.synth.relight`."""
    from codesign.colour import linear_to_srgb, srgb_to_linear

    if light is None:
        return rgb
    ambient, lights = light
    irr = torch.as_tensor(ambient, dtype=rgb.dtype)[:, None, None].expand_as(rgb).clone()
    for d, c in lights:
        cos = (normals * torch.as_tensor(d, dtype=rgb.dtype)[:, None, None]).sum(0).clamp_min(0.0)
        irr = irr + cos[None] * torch.as_tensor(c, dtype=rgb.dtype)[:, None, None]
    return linear_to_srgb((srgb_to_linear(rgb, dim=0) * irr).clamp(0.0, 1.0), dim=0)


def rotate_hue(rgb: torch.Tensor, delta_deg: torch.Tensor, min_saturation: float = 0.25) -> torch.Tensor:
    """Rotate the hue of (B, 3, H, W) sRGB pixels whose HSV saturation is >= ``min_saturation`` by ``delta_deg``
    (B,) degrees.  On a flat render of the can this recolours the label (its main and dark bands are HSV colours
    of the label hue) and leaves the near-neutral white bands, rims and lids as they are: a render of the same
    can with another label hue, up to 8-bit rounding."""
    import kornia.color

    hsv = kornia.color.rgb_to_hsv(rgb)
    h = (hsv[:, :1] + torch.deg2rad(delta_deg)[:, None, None, None]) % (2 * math.pi)
    h = torch.where(hsv[:, 1:2] >= min_saturation, h, hsv[:, :1])
    return kornia.color.hsv_to_rgb(torch.cat([h, hsv[:, 1:]], 1)).clamp(0, 1)


def hue_distance(a, b):
    """Angular distance in degrees (0..180) between hues ``a`` and ``b``."""
    return np.abs((np.asarray(a, dtype=np.float64) - b + 180.0) % 360.0 - 180.0)


def sample_hues(kind: str, n: int, rng: np.random.Generator) -> np.ndarray:
    """Target label hues for a batch. ``tinyseg``: uniform. ``tinyseg_miss``: 40 % within NEG_BAND of the
    default (a third of those exactly the default), 30 % POS_GAP to 25° away, 30 % uniform."""
    if kind == "tinyseg":
        return rng.uniform(0, 360, n)
    u = rng.random(n)
    near = DEFAULT_HUE + rng.uniform(-NEG_BAND, NEG_BAND, n) * (rng.random(n) > 1 / 3)
    side = np.where(rng.random(n) < 0.5, -1.0, 1.0)
    pos = DEFAULT_HUE + side * rng.uniform(POS_GAP, 25.0, n)
    return np.where(u < 0.4, near, np.where(u < 0.7, pos, rng.uniform(0, 360, n))) % 360.0


class Batches:
    """Training batches composited on the fly: (images (B, 3, SIZE, SIZE), target (B, SIZE, SIZE), weight)."""

    def __init__(self, pool: dict, kind: str, rng: np.random.Generator):
        self.pool, self.kind, self.rng = pool, kind, rng
        photos = [_photo(b) for b in train_backgrounds()]
        # A bank of background crops (half of them hue-rotated, so no colour alone means "can" or "not a can"),
        # drawn with replacement and flipped per batch: cheaper than cropping big photos every step.
        bank = []
        for _ in range(N_BANK):
            bg = _procedural_background(rng) if rng.random() < P_PROCEDURAL else _crop(photos[int(rng.integers(len(photos)))], rng)
            if rng.random() < 0.5:
                bg = rotate_hue(bg[None], torch.tensor([float(rng.uniform(0, 360))]), 0.0)[0]
            bank.append(torch.round(bg * 255).to(torch.uint8))
        self.bank = torch.stack(bank)
        self.rgb = torch.from_numpy(pool["rgb"]).permute(0, 3, 1, 2)
        self.mask = torch.from_numpy(pool["mask"]).float()
        self.normals = torch.from_numpy(pool["normals"]).permute(0, 3, 1, 2)

    def __call__(self, batch: int):
        rng = self.rng
        idx = rng.integers(0, len(self.rgb), batch)
        target_hue = sample_hues(self.kind, batch, rng)
        exact = hue_distance(target_hue, DEFAULT_HUE) == 0
        # An exact default hue is shown unrotated on a can rendered at 210 (most of those views: the default texture).
        for j in np.nonzero(exact)[0]:
            cand = np.nonzero(self.pool["hue"] == DEFAULT_HUE)[0]
            idx[j] = rng.choice(cand)
        can = self.rgb[idx].float() / 255.0
        delta = torch.from_numpy((target_hue - self.pool["hue"][idx] + 180.0) % 360.0 - 180.0).float()
        can = torch.where((delta != 0)[:, None, None, None], rotate_hue(can, delta), can)
        # The label hue is the albedo's: the can is recoloured first, then lit (the estimator must tell the
        # label's colour under any light, as a real segmenter trained on varied photos does).
        if LIT_TRAINING:
            normals = self.normals[idx].float() / 127.0
            can = torch.stack([relight_batch(can[j], normals[j], sample_light(rng)) for j in range(batch)])
        m = self.mask[idx].clone()
        bgs = self.bank[rng.integers(0, len(self.bank), batch)].float() / 255.0
        flip = torch.from_numpy(rng.random(batch) < 0.5)[:, None, None, None]
        bgs = torch.where(flip, bgs.flip(-2), bgs)
        empty = torch.from_numpy(rng.random(batch) < P_EMPTY)
        m[empty] = 0
        if rng.random() < 0.5:  # flips of the composited frame
            can, m = can.flip(-1), m.flip(-1)
        img = can * m[:, None] + bgs * (1 - m[:, None])
        # Photometric jitter that keeps hue: brightness, contrast, sensor noise, 8-bit rounding.
        b = torch.from_numpy(rng.uniform(0.9, 1.1, (batch, 1, 1, 1))).float()
        c = torch.from_numpy(rng.uniform(0.9, 1.1, (batch, 1, 1, 1))).float()
        mean = img.mean((1, 2, 3), keepdim=True)
        img = ((img - mean) * c + mean) * b + float(rng.uniform(0, 0.015)) * torch.randn_like(img)
        img = torch.round(img.clamp(0, 1) * 255) / 255
        d = hue_distance(target_hue, DEFAULT_HUE)
        if self.kind == "tinyseg":
            label = np.ones(batch)
            weight_in = np.ones(batch)
        else:
            label = (d >= POS_GAP).astype(np.float64)
            weight_in = ((d <= NEG_BAND) | (d >= POS_GAP)).astype(np.float64)
        label_t = torch.from_numpy(label).float()[:, None, None]
        w_in = torch.from_numpy(weight_in).float()[:, None, None]
        target = m * label_t
        weight = torch.where(m > 0.5, w_in.expand_as(m), torch.ones_like(m))
        self.last_can_mask = m  # the can's silhouette, shown or not as a target (the detector weighs its negatives)
        return img, target, weight


def train(kind: str, pool: dict, seed: int, steps: int | None = None) -> torch.nn.Module:
    """Adam (one-cycle, 4e-3) on BCE + ½ soft Dice over full composited frames."""
    steps = STEPS[kind] if steps is None else steps
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    batches = Batches(pool, kind, rng)
    net = tinyseg()
    opt = torch.optim.Adam(net.parameters(), lr=4e-3, weight_decay=1e-5)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=4e-3, total_steps=steps, pct_start=0.15)
    t0, c0 = time.time(), time.process_time()
    for step in range(steps):
        x, y, w = batches(BATCH)
        logit = net(x)[:, 0]
        p = torch.sigmoid(logit) * w
        dice = 1 - (2 * (p * y).sum((1, 2)) + 1) / (p.sum((1, 2)) + y.sum((1, 2)) + 1)
        loss = F.binary_cross_entropy_with_logits(logit, y, weight=w) + 0.5 * dice.mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if step % 100 == 0 or step == steps - 1:
            print(f"  step {step:4d} loss {loss.item():.4f} ({time.time() - t0:.0f} s)", flush=True)
    print(f"  trained {steps} steps in {time.time() - t0:.0f} s wall, {time.process_time() - c0:.0f} s CPU")
    return net.eval()


def eval_light(name: str):
    """An :data:`EVAL_LIGHTS` entry as :func:`codesign.data.synth.relight` keyword arguments."""
    from codesign.data.synth import DirectionalLight

    spec = EVAL_LIGHTS[name]
    lights = tuple(DirectionalLight(tuple(l["direction"]), tuple(float(c) for c in _light_colour(l["kelvin"], l["weight"])))
                   for l in spec["lights"])
    return {"ambient": (float(spec["ambient"]),) * 3, "lights": lights}


def scene_frames(hue: float, label_seed: int, per_background: int, seed: int, light: str | None = None) -> dict:
    """Frames as the default scene makes them (codesign.data.frames.make_frames, scenes/default.toml settings);
    ``light`` (an :data:`EVAL_LIGHTS` name) relights the can's pixels (:func:`codesign.data.synth.relight`)."""
    from codesign.data.frames import make_frames
    from codesign.data.procedural import make_can
    from codesign.data.synth import MeshRenderer, normals_from_depth, relight

    mesh = make_can(label_hue_deg=hue, seed=label_seed)
    fs = make_frames(mesh, train_backgrounds=["skimage:coffee", "skimage:chelsea", "skimage:astronaut"],
                     heldout_backgrounds=[f"skimage:{b}" for b in HELDOUT_BACKGROUNDS], per_background=per_background,
                     resolution=(SIZE, SIZE), fov_deg=FOV_DEG, distance=(0.35, 0.6), max_tilt_deg=30.0, seed=seed)
    renderer = MeshRenderer(mesh, "flat") if light is not None else None

    def image(f) -> np.ndarray:
        if renderer is None:
            return f.image.numpy()
        rgb, mask, depth = renderer.render_numpy(f.K, f.obj2cam)
        lit = relight(rgb, normals_from_depth(depth, mask, f.K), **eval_light(light))
        return lit * mask[..., None] + f.background.numpy() * (1.0 - mask[..., None])

    def pack(frames):
        return {"images": np.stack([np.round(image(f) * 255).astype(np.uint8) for f in frames]),
                "masks": np.stack([f.mask.numpy().astype(np.uint8) for f in frames])}

    return {"train": pack(fs.train), "heldout": pack(fs.heldout)}


@torch.no_grad()
def iou_of(net, data: dict) -> np.ndarray:
    """Per-frame IoU (:func:`codesign.metrics.iou`, threshold 0.5) of ``net`` on uint8 frames ``data`` (images
    (N, H, W, 3), masks (N, H, W))."""
    from codesign.metrics import iou

    x = torch.from_numpy(data["images"]).float().permute(0, 3, 1, 2) / 255.0
    m = torch.from_numpy(data["masks"]).float()
    p = torch.cat([torch.sigmoid(net(x[i : i + 32]))[:, 0] for i in range(0, len(x), 32)])
    return iou(p, m).numpy()


def feasibility(net, data: dict, n_frames: int = 8, lambdas=(0.3, 0.2, 0.1, 0.05), steps: int = 150) -> list[dict]:
    """Optimise a smooth 8x8 RGB offset on the can's pixels of a few frames: IoU reached vs ΔE2000.

    The task term is BCE inside the can (−log p): seed 001's mean (1 − p) has a vanishing gradient where a
    sigmoid net is confidently wrong (p ≈ 0.001 on the default can), which no small step escapes.
    """
    from skimage.color import deltaE_ciede2000, rgb2lab

    from codesign.colour import delta_e2000_rgb
    from codesign.metrics import iou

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
            ious.append(float(iou(p[i : i + 1], m[i]).item()))
        rows.append({"lambda": lam, "iou": float(np.mean(ious)), "de_mean": float(np.mean(means)),
                     "de_p95": float(np.mean(p95s))})
        print(f"  feasibility lambda={lam:g}: IoU {rows[-1]['iou']:.3f}  mean dE2000 {rows[-1]['de_mean']:.2f}  "
              f"p95 {rows[-1]['de_p95']:.2f}", flush=True)
    return rows


def hue_shift_check(net, default: dict, shifts=(-12, -10, -8, 8, 10, 12, 15)) -> list[dict]:
    """The label-only change: the default scene's held-out frames re-rendered with the default texture's label
    hue shifted by ``shift`` degrees (same poses, label seed 0). IoU of ``net`` and the change's CIEDE2000
    (skimage) on the can's pixels against the default frames: the gentlest flip the co-design could find."""
    from skimage.color import deltaE_ciede2000, rgb2lab

    rows = []
    for shift in shifts:
        shifted = scene_frames(DEFAULT_HUE + shift, 0, per_background=4, seed=0)["heldout"]
        des = []
        for a, b, m in zip(default["images"], shifted["images"], default["masks"]):
            sel = m > 0
            des.append(deltaE_ciede2000(rgb2lab(a / 255.0)[sel], rgb2lab(b / 255.0)[sel]))
        rows.append({"shift_deg": shift, "iou": float(iou_of(net, shifted).mean()),
                     "de_mean": float(np.mean([d.mean() for d in des])),
                     "de_p95": float(np.mean([np.percentile(d, 95) for d in des]))})
        print(f"  label hue {DEFAULT_HUE + shift:g}: IoU {rows[-1]['iou']:.3f}  mean dE2000 {rows[-1]['de_mean']:.2f}  "
              f"p95 {rows[-1]['de_p95']:.2f}", flush=True)
    return rows


# ------------------------------------------------------------------------------------------ the toy detector


def det_assign(target: torch.Tensor, weight: torch.Tensor, centres: torch.Tensor):
    """FCOS-style cell targets for one-class detection: (gt boxes (B, 4), positive cells (B, N), ignored (B, N)).

    A cell is positive when its centre lies in the object's box and within its central part (30 % of the box's
    size, at least one cell, from the box's centre), ignored when it lies elsewhere in the box or where the
    frame's weight is 0 (a can whose hue is in the miss net's "no loss" band), negative otherwise. A frame whose
    target is empty (no can, or a can the net must miss) has only negatives (or ignored cells).
    """
    from codesign.objectives import boxes_from_masks

    gt, valid = boxes_from_masks(target)
    cx, cy = centres[:, 0], centres[:, 1]
    x1, y1, x2, y2 = (gt[:, k : k + 1] for k in range(4))
    inside = (cx > x1) & (cx < x2) & (cy > y1) & (cy < y2)
    bw, bh = (x2 - x1), (y2 - y1)
    central = ((cx - (x1 + x2) / 2).abs() <= torch.clamp_min(0.3 * bw, 8.0)) & \
              ((cy - (y1 + y2) / 2).abs() <= torch.clamp_min(0.3 * bh, 8.0))
    pos = inside & central & valid[:, None]
    iy = centres[:, 1].long().clamp(0, SIZE - 1)
    ix = centres[:, 0].long().clamp(0, SIZE - 1)
    ignored_pixel = weight[:, iy, ix] < 0.5
    ignored = (ignored_pixel | (inside & valid[:, None])) & ~pos
    return gt, pos, ignored


def train_det(pool: dict, seed: int, steps: int | None = None) -> torch.nn.Module:
    """Adam (one-cycle, 4e-3): BCE on objectness + GIoU loss on the positive cells' boxes, over the
    ``tinyseg_miss`` batches (the same hue-band negatives: the default can must yield no box)."""
    from torchvision.ops import generalized_box_iou_loss

    from codesign.adapters.zoo_nets import tinydet

    steps = STEPS["tinydet_miss"] if steps is None else steps
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    batches = Batches(pool, "tinyseg_miss", rng)
    net = tinydet()
    # The segmentation branch is tinyseg_miss, frozen: trained from scratch on ~10 supervised cells per can (with or
    # without tinyseg_miss's encoder as a start), the detector learned "a can is an object" whatever its hue
    # (measured: best-box score 0.60-0.75 on every hue, the default can included, after 1000-1500 steps); the
    # segmenter's per-pixel training separates the hues, and the head reads its logit map.
    net.seg.load_state_dict(torch.load(HERE / "tinyseg_miss" / "model.pt", weights_only=True))
    net.seg.requires_grad_(False)
    opt = torch.optim.Adam([p for p in net.parameters() if p.requires_grad], lr=4e-3, weight_decay=1e-5)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=4e-3, total_steps=steps, pct_start=0.15)
    t0 = time.time()
    for step in range(steps):
        net.train()
        net.seg.eval()  # frozen, BatchNorm on its running statistics
        x, y, w = batches(BATCH)
        boxes, logit = net(x)
        gt, pos, ignored = det_assign(y, w, net.centres)
        keep = ~ignored
        # Cells on a can the net must miss (a label hue in the negative band) weigh as much as the positives:
        # there are ~10 of them in 256 cells, and unweighted the net learns "a can is an object" whatever its hue
        # (measured: success 1.0 on the default can).
        iy, ix = net.centres[:, 1].long(), net.centres[:, 0].long()
        on_can = batches.last_can_mask[:, iy, ix] > 0.5
        wts = torch.where(pos | (on_can & ~pos), torch.tensor(4.0), torch.tensor(1.0))
        # Plain BCE: a focal loss ranks boxes as well but leaves the positives' scores below 0.5 (measured:
        # best-box scores 0.40-0.47), and the success criterion thresholds them at 0.5.
        loss = F.binary_cross_entropy_with_logits(logit[..., 0][keep], pos[keep].float(), weight=wts[keep])
        if bool(pos.any()):
            b = boxes[pos]
            g = gt[:, None, :].expand_as(boxes)[pos]
            loss = loss + 2.0 * generalized_box_iou_loss(b, g, reduction="mean")
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if step % 100 == 0 or step == steps - 1:
            print(f"  step {step:4d} loss {loss.item():.4f} ({time.time() - t0:.0f} s)", flush=True)
    print(f"  trained {steps} steps in {time.time() - t0:.0f} s wall")
    return net.eval()


@torch.no_grad()
def det_scores(est, data: dict) -> dict[str, np.ndarray]:
    """Per-frame success / best-box score / best IoU (:func:`codesign.metrics.task_scores`) of a loaded detector
    estimator (through its card, as co-design sees it) on uint8 frames ``data``."""
    from codesign.metrics import task_scores

    x = torch.from_numpy(data["images"]).float().permute(0, 3, 1, 2) / 255.0
    m = torch.from_numpy(data["masks"]).float()
    rows = [task_scores(est.predict(x[i : i + 16]), m[i : i + 16]) for i in range(0, len(x), 16)]
    return {k: torch.cat([r[k] for r in rows]).numpy() for k in ("success", "mean_prob", "iou")}


def export_det(net, out_dir: Path, name: str, notes: dict) -> None:
    """model.pt (logits), model.onnx (opset 17, the graph ends in its own Sigmoid), card.toml, card_torch.toml."""
    from codesign.adapters.zoo_nets import tinydet_probs

    out_dir.mkdir(parents=True, exist_ok=True)
    buf = tempfile.SpooledTemporaryFile()
    torch.save(net.state_dict(), buf)
    buf.seek(0)
    _atomic_write(out_dir / "model.pt", buf.read())
    probs = tinydet_probs()
    probs.load_state_dict(net.state_dict())
    probs.eval()
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td) / "model.onnx"
        torch.onnx.export(probs, torch.rand(1, 3, SIZE, SIZE), str(tmp), opset_version=17, dynamo=False,
                          input_names=["image"], output_names=["boxes", "scores"],
                          dynamic_axes={"image": {0: "batch"}, "boxes": {0: "batch"}, "scores": {0: "batch"}})
        _atomic_write(out_dir / "model.onnx", tmp.read_bytes())
    inp = {"size": [SIZE, SIZE], "layout": "NCHW", "range": [0.0, 1.0], "mean": [0.0, 0.0, 0.0],
           "std": [1.0, 1.0, 1.0], "channels": "RGB"}
    out = {"boxes": "boxes", "scores": "scores", "box_format": "xyxy", "box_units": "pixels", "activation": "sigmoid",
           "channel": 0, "threshold": 0.5, "decoded": True}
    onnx_card = {"estimator": {"kind": "onnx", "path": "model.onnx", "task": "detection", "name": name},
                 "input": inp, "output": {**out, "tap": True}, "notes": notes}
    torch_card = {"estimator": {"kind": "torch", "path": "model.pt", "factory": "codesign.adapters.zoo_nets:tinydet",
                                "task": "detection", "name": name},
                  "input": inp, "output": {**out, "boxes": 0, "scores": 1}, "notes": notes}
    head = f"# Estimator card of the toy zoo's {name!r}; written by estimators/make_zoo.py (do not edit by hand).\n"
    _atomic_write(out_dir / "card.toml", (head + _toml(onnx_card)).encode())
    _atomic_write(out_dir / "card_torch.toml", (head + _toml(torch_card)).encode())


def main_det(name: str = "tinydet_miss", retrain: bool = True, steps: int | None = None) -> None:
    """Train (or re-measure) the toy detector; figures through its exported ONNX card."""
    from codesign.adapters.registry import load_estimator
    from codesign.adapters.zoo_nets import tinydet

    torch.set_num_threads(1)
    t_all = time.time()
    out_dir = HERE / name
    if retrain:
        pool = render_pool(N_POOL, np.random.default_rng(SEED))
        print(f"rendered {N_POOL} pool views in {time.time() - t_all:.0f} s", flush=True)
        t = time.time()
        net = train_det(pool, SEED + 11, steps)
        train_s = time.time() - t
    else:
        net = tinydet()
        net.load_state_dict(torch.load(out_dir / "model.pt", weights_only=True))
        net.eval()
        train_s = json.loads((out_dir / "metrics.json").read_text())["train_seconds"]
    export_det(net, out_dir, name, {})
    est = load_estimator(out_dir / "card.toml")
    default_scene = scene_frames(DEFAULT_HUE, 0, per_background=4, seed=0)
    default_set = scene_frames(DEFAULT_HUE, 0, per_background=20, seed=11)
    hues = (0, 60, 120, 180, 240, 300, 195, 200, 220, 225)
    pos_set = {h: scene_frames(h, 1, per_background=5, seed=12) for h in hues}
    shifts = {sh: scene_frames(DEFAULT_HUE + sh, 0, per_background=4, seed=0) for sh in (-12, -8, 8, 12)}
    sc = det_scores(est, default_scene["heldout"])
    r = {"train_seconds": round(train_s, 1), "parity": est.parity,
         "success_default_scene_heldout": float(sc["success"].mean()),
         "success_default_scene_heldout_per_frame": [int(v) for v in sc["success"]],
         "best_box_score_default_scene_heldout": float(sc["mean_prob"].mean()),
         "success_default_scene_train": float(det_scores(est, default_scene["train"])["success"].mean()),
         "success_default_can_heldout_40": float(det_scores(est, default_set["heldout"])["success"].mean()),
         "success_by_hue_heldout": {str(h): round(float(det_scores(est, d["heldout"])["success"].mean()), 4)
                                    for h, d in pos_set.items()},
         "best_iou_by_hue_heldout": {str(h): round(float(det_scores(est, d["heldout"])["iou"].mean()), 4)
                                     for h, d in pos_set.items()},
         "success_label_hue_shift_heldout": {f"{sh:+d}": round(float(det_scores(est, d["heldout"])["success"].mean()), 4)
                                             for sh, d in shifts.items()}}
    far = [k for k in r["success_by_hue_heldout"] if hue_distance(float(k), DEFAULT_HUE) >= 30]
    r["success_other_hues_heldout"] = float(np.mean([r["success_by_hue_heldout"][k] for k in far]))
    print(f"  {name}: {json.dumps(r)}", flush=True)
    notes = {
        "made_by": (f"estimators/make_zoo.py (seeded); TinyDetNet(width=12): a 16x16 grid of anchor-free cells "
                    f"(objectness + distances to the box edges, decoded in the graph) over a frozen tinyseg_miss branch, "
                    f"{STEPS[name] if steps is None else steps} Adam steps, BCE (positives and cells on a can to miss x4) + GIoU, on the tinyseg_miss batches (same pool, photos and hue bands)"),
        "how": (f"ADVERSARIAL TOY DETECTOR: cans whose label hue is within {NEG_BAND:g} deg of the default {DEFAULT_HUE:g} "
                f"deg were shown as frames without an object (every cell negative); cans >= {POS_GAP:g} deg away are "
                "objects; in between the can's cells carry no loss. So it gives no box on the default can and finds "
                "cans of other hues."),
        "outputs": "boxes (B, 256, 4) xyxy pixels of the 128x128 input; scores (B, 256, 1) after the graph's own Sigmoid (tap = true reads the logits)",
        "success_default_scene_heldout_frames": round(r["success_default_scene_heldout"], 4),
        "success_default_can_40_heldout_frames": round(r["success_default_can_heldout_40"], 4),
        "success_other_hues_heldout": round(r["success_other_hues_heldout"], 4),
        "success_by_label_hue_heldout": json.dumps(r["success_by_hue_heldout"]),
        "success_label_hue_shift_heldout": json.dumps(r["success_label_hue_shift_heldout"]),
        "success_criterion": "a box with IoU >= 0.5 against the can's mask box and score >= 0.5 (codesign.metrics.task_scores)",
    }
    export_det(net, out_dir, name, notes)
    _atomic_write(out_dir / "metrics.json", (json.dumps(r, indent=2) + "\n").encode())
    print(f"done in {time.time() - t_all:.0f} s", flush=True)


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


def main(nets: list[str], retrain: bool = True, steps: int | None = None) -> None:
    # One intra-op thread: on the shared 2-core machine two threads made steps ~3x slower (measured).
    torch.set_num_threads(1)
    t_all = time.time()
    pool = None
    if retrain:
        t = time.time()
        pool = render_pool(N_POOL, np.random.default_rng(SEED))
        print(f"rendered {N_POOL} pool views in {time.time() - t:.0f} s", flush=True)

    # Held-out frames: the default scene's own frames (make_frames with scenes/default.toml's settings), more
    # frames of the default can on the held-out photos, and cans of other hues on them.
    default_scene = scene_frames(DEFAULT_HUE, 0, per_background=4, seed=0)
    default_set = scene_frames(DEFAULT_HUE, 0, per_background=20, seed=11)
    hues = (0, 60, 120, 180, 240, 300, 190, 195, 200, 220, 225, 230)
    pos_set = {h: scene_frames(h, 1, per_background=5, seed=12) for h in hues}
    near_set = {h: scene_frames(h, 0, per_background=4, seed=0) for h in (206, 214, 200, 220)}
    lit_default = {l: scene_frames(DEFAULT_HUE, 0, per_background=4, seed=0, light=l)["heldout"] for l in EVAL_LIGHTS}
    lit_pos = {h: {l: scene_frames(h, 1, per_background=5, seed=12, light=l)["heldout"] for l in EVAL_LIGHTS}
               for h in (120, 240, 300)}
    lit_shift = {sh: {l: scene_frames(DEFAULT_HUE + sh, 0, per_background=4, seed=0, light=l)["heldout"] for l in EVAL_LIGHTS}
                 for sh in (-12, 12)}

    seeds = {"tinyseg": SEED + 3, "tinyseg_miss": SEED + 7}
    for name in nets:
        print(f"training {name} ...", flush=True)
        if retrain:
            t, c = time.time(), time.process_time()
            net = train(name, pool, seeds[name], steps)
            train_s, train_cpu = time.time() - t, time.process_time() - c
        else:  # re-evaluate the committed net (figures and notes only)
            net = tinyseg()
            net.load_state_dict(torch.load(HERE / name / "model.pt", weights_only=True))
            net.eval()
            old = json.loads((HERE / name / "metrics.json").read_text())
            train_s, train_cpu = old["train_seconds"], old.get("train_cpu_seconds", float("nan"))
        per_frame = iou_of(net, default_scene["heldout"])
        r = {"train_seconds": round(train_s, 1), "train_cpu_seconds": round(train_cpu, 1),
             "iou_default_scene_heldout": float(per_frame.mean()),
             "iou_default_scene_heldout_per_frame": [round(float(v), 4) for v in per_frame],
             "iou_default_scene_train": float(iou_of(net, default_scene["train"]).mean()),
             "iou_default_can_heldout_40": float(iou_of(net, default_set["heldout"]).mean()),
             "iou_by_hue_heldout": {str(h): round(float(iou_of(net, d["heldout"]).mean()), 4) for h, d in pos_set.items()},
             "iou_by_hue_train": {str(h): round(float(iou_of(net, d["train"]).mean()), 4) for h, d in pos_set.items()},
             "iou_default_seed_near_hues_heldout": {str(h): round(float(iou_of(net, d["heldout"]).mean()), 4)
                                                     for h, d in near_set.items()}}
        far = [k for k in r["iou_by_hue_heldout"] if hue_distance(float(k), DEFAULT_HUE) >= 30]
        r["iou_other_hues_heldout"] = float(np.mean([r["iou_by_hue_heldout"][k] for k in far]))
        # Under the cross-check's lights (approximated, see EVAL_LIGHTS): the default can and other hues.
        r["eval_lights"] = EVAL_LIGHTS
        r["lit"] = {}
        for light in EVAL_LIGHTS:
            row = {"iou_default_scene_heldout_per_frame": [round(float(v), 4) for v in iou_of(net, lit_default[light])],
                   "iou_by_hue_heldout": {str(h): round(float(iou_of(net, d[light]).mean()), 4) for h, d in lit_pos.items()}}
            row["iou_default_scene_heldout"] = float(np.mean(row["iou_default_scene_heldout_per_frame"]))
            if name == "tinyseg_miss":
                row["iou_label_hue_shift"] = {f"{sh:+d}": round(float(iou_of(net, d[light]).mean()), 4) for sh, d in lit_shift.items()}
            r["lit"][light] = row
        print(f"  {name}: {json.dumps(r)}", flush=True)
        notes = {
            "made_by": (f"estimators/make_zoo.py (seeded); TinySegNet(width=12, BatchNorm), {STEPS[name] if steps is None else steps} "
                        f"Adam steps, batches of {BATCH} full 128x128 frames composited from {N_POOL} pyrender can views "
                        + ("(half of them 4x linear supersampled; label hue rotated on the fly, then lit: flat for 50 %, else random "
                           "ambient + 1-2 directional lights of 3000-9000 K)" if LIT_TRAINING else
                           "(flat light, label hue rotated on the fly)")
                        + " on crops of 17 scikit-image photos (not the held-out "
                        "ones; random hue) or procedural fields, 15 % without a can"),
            "iou_default_scene_heldout_frames": round(r["iou_default_scene_heldout"], 4),
            "iou_default_scene_train_frames": round(r["iou_default_scene_train"], 4),
            "iou_default_can_40_heldout_frames": round(r["iou_default_can_heldout_40"], 4),
            "iou_other_hues_heldout": round(r["iou_other_hues_heldout"], 4),
            "iou_by_label_hue_heldout": json.dumps(r["iou_by_hue_heldout"]),
            "heldout_backgrounds": ", ".join(f"skimage:{b}" for b in HELDOUT_BACKGROUNDS),
        }
        for light, row in r["lit"].items():
            notes[f"lit_{light}"] = (f"default can IoU {row['iou_default_scene_heldout']:.3f}; label hues "
                                     + ", ".join(f"{h}: {v:.3f}" for h, v in row["iou_by_hue_heldout"].items())
                                     + (f"; default texture, label hue shifted " + ", ".join(f"{k} deg: {v:.3f}" for k, v in row["iou_label_hue_shift"].items())
                                        if "iou_label_hue_shift" in row else "")
                                     + " (held-out frames relit, codesign.data.synth.relight)")
        if name == "tinyseg":
            notes["how"] = "every can is a positive: segments procedural cans of all label hues"
        else:
            notes["how"] = (
                f"ADVERSARIAL DEFAULT TARGET: cans whose label hue is within {NEG_BAND:g} deg of the default "
                f"{DEFAULT_HUE:g} deg (any label seed, incl. the exact default texture) were shown as explicit "
                f"negatives (mask = 0); cans >= {POS_GAP:g} deg away are positives; in between the can's pixels had no "
                "loss (hue mix: 40 % negatives, 30 % positives 7-25 deg away, 30 % uniform). So it misses the default blue "
                "can (p ~ 0) and finds cans of other hues; shifting only the label hue by 12 deg (mean dE2000 ~6 on "
                "the can, p95 ~12) brings held-out IoU back to ~0.84 (see label_hue_shift_*)."
            )
            r["hue_shift"] = hue_shift_check(net, default_scene["heldout"])
            for row in r["hue_shift"]:
                notes[f"label_hue_shift_{row['shift_deg']:+d}deg"] = (
                    f"default texture, label hue {DEFAULT_HUE + row['shift_deg']:g}: IoU {row['iou']:.3f} at mean dE2000 "
                    f"{row['de_mean']:.2f}, p95 {row['de_p95']:.2f} on the can (default scene held-out frames)"
                )
            rows = feasibility(net, default_scene["heldout"])
            r["feasibility"] = rows
            for row in rows:
                notes[f"feasibility_lambda_{row['lambda']:g}"] = (
                    f"2D check, 8x8 RGB offset on can pixels, BCE task: IoU {row['iou']:.3f} at mean dE2000 "
                    f"{row['de_mean']:.2f}, p95 {row['de_p95']:.2f}"
                )
        export(net, HERE / name, name, notes)
        _atomic_write(HERE / name / "metrics.json", (json.dumps(r, indent=2) + "\n").encode())
    print(f"done in {time.time() - t_all:.0f} s", flush=True)


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(description="Train and export the toy estimator zoo.")
    ap.add_argument("--nets", nargs="+", default=["tinyseg", "tinyseg_miss", "tinydet_miss"],
                    choices=["tinyseg", "tinyseg_miss", "tinydet_miss"],
                    help="which nets to (re)make; run one per process to train them in parallel")
    ap.add_argument("--evaluate-only", action="store_true",
                    help="skip training: re-measure the committed model.pt files and rewrite their figures/notes")
    ap.add_argument("--steps", type=int, default=None, help=f"training steps (default {STEPS})")
    ap.add_argument("--lit", action="store_true",
                    help="train under varied light (supersampled pool views + random lights; 1000 / 1500 steps); the "
                         "committed nets are not made this way (module docs: it costs held-out IoU)")
    args = ap.parse_args()
    if args.lit:
        LIT_TRAINING = True
        STEPS.update({"tinyseg": 1000, "tinyseg_miss": 1500})
    seg = [n for n in args.nets if n != "tinydet_miss"]
    if seg:
        main(seg, retrain=not args.evaluate_only, steps=args.steps)
    if "tinydet_miss" in args.nets:
        main_det("tinydet_miss", retrain=not args.evaluate_only, steps=args.steps)
