"""Pinhole cameras, poses and pixel -> ray generation.

Conventions (fixed once for the whole package):

* Poses are camera-to-world 4x4 matrices in the OpenGL / Blender / nerfstudio convention:
  camera x right, y up, the camera looks down -z.
* Intrinsics are ``fx, fy, cx, cy`` in pixels for an image of ``width x height``; pixel ``(u, v)`` has its
  centre at ``(u + 0.5, v + 0.5)``; ``v`` grows downwards (image rows).
* Object poses in scene frames are object-to-camera 4x4 matrices in the same (OpenGL) camera axes, so the
  camera-to-object pose is their inverse and the object frame plays the role of the world frame.

Converters to OpenCV (x right, y down, +z forward) flip the camera's y and z axes.

Example:
    >>> K = Intrinsics(fx=100.0, fy=100.0, cx=64.0, cy=64.0, width=128, height=128)
    >>> c2w = torch.eye(4)
    >>> o, d = pixel_rays(K, c2w)
    >>> tuple(o.shape), tuple(d.shape)
    ((128, 128, 3), (128, 128, 3))
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import torch
from torch import Tensor

__all__ = [
    "Intrinsics",
    "OPENGL_TO_OPENCV",
    "opengl_to_opencv",
    "opencv_to_opengl",
    "pixel_rays",
    "pixel_grid",
    "project_points",
    "invert_pose",
]

# Flips camera y and z: the same matrix maps OpenGL camera axes to OpenCV ones and back.
OPENGL_TO_OPENCV = torch.diag(torch.tensor([1.0, -1.0, -1.0, 1.0], dtype=torch.float64))


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels, with optional OpenCV/COLMAP lens distortion.

    ``distortion`` holds ``(k1, k2, k3, p1, p2)`` as nerfstudio and COLMAP's OPENCV model write them
    (radial k1, k2, k3; tangential p1, p2); all zeros means an ideal pinhole.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    distortion: tuple[float, float, float, float, float] = field(default=(0.0, 0.0, 0.0, 0.0, 0.0))

    @property
    def has_distortion(self) -> bool:
        return any(abs(c) > 0.0 for c in self.distortion)

    def matrix(self, dtype: torch.dtype = torch.float32) -> Tensor:
        """3x3 calibration matrix."""
        return torch.tensor(
            [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=dtype
        )

    def scaled(self, factor: float) -> "Intrinsics":
        """Intrinsics of the same camera with the image resized by ``factor`` (e.g. 0.25 to downsample 4x).

        Pixel centres stay consistent because the principal point scales with the image edges.
        """
        w, h = round(self.width * factor), round(self.height * factor)
        sx, sy = w / self.width, h / self.height
        return replace(self, fx=self.fx * sx, fy=self.fy * sy, cx=self.cx * sx, cy=self.cy * sy, width=w, height=h)

    @staticmethod
    def from_fov(fov_x: float, width: int, height: int) -> "Intrinsics":
        """Square-pixel intrinsics from a horizontal field of view in radians (Blender's camera_angle_x)."""
        f = 0.5 * width / torch.tan(torch.tensor(0.5 * fov_x, dtype=torch.float64)).item()
        return Intrinsics(fx=f, fy=f, cx=width / 2.0, cy=height / 2.0, width=width, height=height)


def invert_pose(T: Tensor) -> Tensor:
    """Inverse of rigid 4x4 transforms (..., 4, 4), using R^T rather than a general inverse."""
    R, t = T[..., :3, :3], T[..., :3, 3:]
    out = torch.zeros_like(T)
    out[..., :3, :3] = R.transpose(-1, -2)
    out[..., :3, 3:] = -R.transpose(-1, -2) @ t
    out[..., 3, 3] = 1.0
    return out


def opengl_to_opencv(c2w: Tensor) -> Tensor:
    """Camera-to-world pose (..., 4, 4) from OpenGL camera axes to OpenCV camera axes."""
    return c2w @ OPENGL_TO_OPENCV.to(c2w)


def opencv_to_opengl(c2w: Tensor) -> Tensor:
    """Camera-to-world pose (..., 4, 4) from OpenCV camera axes to OpenGL camera axes."""
    return c2w @ OPENGL_TO_OPENCV.to(c2w)


def pixel_grid(K: Intrinsics, dtype: torch.dtype = torch.float32, device=None) -> Tensor:
    """Pixel centres (H, W, 2) as (u + 0.5, v + 0.5)."""
    u = torch.arange(K.width, dtype=dtype, device=device) + 0.5
    v = torch.arange(K.height, dtype=dtype, device=device) + 0.5
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    return torch.stack([uu, vv], dim=-1)


def _undistort(
    xd: Tensor, yd: Tensor, dist: tuple[float, ...], iters: int = 10, newton_steps: int = 3
) -> tuple[Tensor, Tensor]:
    """Invert OpenCV's distortion model on normalised coordinates.

    ``iters`` fixed-point iterations (OpenCV's own scheme: x = (xd - tangential(x)) / radial(x)) bring the
    estimate close, then ``newton_steps`` Newton steps on ``distort(x) - xd`` with the analytic 2x2 Jacobian
    converge quadratically, so the residual is far below 1e-3 px for real lenses (|k1| r^2 well below 1);
    the tests check it against ``cv2.projectPoints``. Where the Jacobian is singular (far outside the
    lens's valid field) the Newton step is skipped.
    """
    k1, k2, k3, p1, p2 = dist
    x, y = xd.clone(), yd.clone()
    for _ in range(iters):
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        dx = 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        dy = p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        x = (xd - dx) / radial
        y = (yd - dy) / radial
    for _ in range(newton_steps):
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        g = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)  # d radial / d r2
        fx, fy = distort(x, y, dist)
        fx, fy = fx - xd, fy - yd
        jxx = radial + 2.0 * x * x * g + 2.0 * p1 * y + 6.0 * p2 * x
        jyy = radial + 2.0 * y * y * g + 6.0 * p1 * y + 2.0 * p2 * x
        jxy = 2.0 * x * y * g + 2.0 * p1 * x + 2.0 * p2 * y
        det = jxx * jyy - jxy * jxy
        ok = det.abs() > torch.finfo(x.dtype).eps
        # Safe divisor on the skipped branch so no inf/NaN appears even where it is discarded.
        det = torch.where(ok, det, torch.ones_like(det))
        step_x = (jyy * fx - jxy * fy) / det
        step_y = (jxx * fy - jxy * fx) / det
        x = torch.where(ok, x - step_x, x)
        y = torch.where(ok, y - step_y, y)
    return x, y


def distort(x: Tensor, y: Tensor, dist: tuple[float, ...]) -> tuple[Tensor, Tensor]:
    """OpenCV's forward distortion of normalised (OpenCV-axis) image coordinates."""
    k1, k2, k3, p1, p2 = dist
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return xd, yd


def pixel_rays(
    K: Intrinsics, c2w: Tensor, pixels: Tensor | None = None, normalize: bool = True
) -> tuple[Tensor, Tensor]:
    """World-space ray origins and directions through pixel positions.

    Args:
        K: intrinsics (distortion, if any, is undone so rays are those of the ideal pinhole).
        c2w: camera-to-world pose (4, 4), OpenGL axes.
        pixels: (..., 2) pixel coordinates (u, v) in pixels, where the centre of pixel (i, j) is
            (i + 0.5, j + 0.5); defaults to every pixel centre, giving (H, W, ...) outputs.
        normalize: return unit directions (else directions have camera-space z = -1).

    Returns:
        origins (..., 3) and directions (..., 3), differentiable w.r.t. ``c2w``.
    """
    if pixels is None:
        pixels = pixel_grid(K, dtype=c2w.dtype, device=c2w.device)
    pixels = pixels.to(c2w.dtype)
    # Normalised coordinates in OpenCV axes (y down), undistorted, then flipped to OpenGL (y up, -z).
    x = (pixels[..., 0] - K.cx) / K.fx
    y = (pixels[..., 1] - K.cy) / K.fy
    if K.has_distortion:
        x, y = _undistort(x, y, K.distortion)
    d_cam = torch.stack([x, -y, -torch.ones_like(x)], dim=-1)
    d = d_cam @ c2w[:3, :3].transpose(0, 1)
    if normalize:
        d = d / torch.linalg.norm(d, dim=-1, keepdim=True)
    o = c2w[:3, 3].expand(d.shape)
    return o, d


def project_points(K: Intrinsics, w2c: Tensor, points: Tensor, apply_distortion: bool = True) -> tuple[Tensor, Tensor]:
    """Project world points (..., 3) to pixel coordinates (..., 2) and camera depth (...,) (positive in front).

    ``w2c`` is the world-to-camera transform in OpenGL axes (for scene frames: the object-to-camera pose).
    A point on the ray of pixel centre (u+0.5, v+0.5) projects back to exactly that position.
    """
    p = points @ w2c[:3, :3].transpose(0, 1) + w2c[:3, 3]
    depth = -p[..., 2]
    x = p[..., 0] / depth
    y = -p[..., 1] / depth
    if apply_distortion and K.has_distortion:
        x, y = distort(x, y, K.distortion)
    uv = torch.stack([K.fx * x + K.cx, K.fy * y + K.cy], dim=-1)
    return uv, depth
