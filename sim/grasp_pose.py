"""Image grasp -> top-down world grasp, with the depth image and the camera.

An image grasp ``(x, y, w, h, theta)`` (:mod:`jaxtog.geometry`) is the gripper's
footprint drawn at the height of the surface it closes on (that is how
:func:`sim.label_images.project_grasps` draws labels). Its world pose, for a gripper that
approaches along the table normal (world +z) whatever the camera's tilt:

1. surface height ``z_top``: a high percentile of the heights of the depth pixels inside
   the rectangle (the top of what lies between the jaws; table pixels are lower);
2. the rectangle's corners (the points ``centre +- (w/2)(cos, sin)theta +- (h/2)(...)``)
   are cast onto the plane ``z = z_top``: their mean is the grasp centre (under
   perspective the image centre pixel is not the projection of the 3D centre), the
   direction of the opening edges is the opening direction in the table plane and their
   length the opening in metres (the jaw edges likewise give the jaw length).

Conventions (those of :class:`sim.scene.CameraSpec`): ``K`` 3x3 pinhole intrinsics in
continuous pixels (pixel (i, j) covers [j, j+1) x [i, i+1)); ``world_T_cam`` 4x4 pose of
the OpenCV camera frame (x right, y down, z forward) in the world; depth in metres
along the optical axis (z-depth), 0 = no reading.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from jaxtog.geometry import grasp_to_corners, corners_to_grasp, wrap_angle


@dataclasses.dataclass(frozen=True)
class WorldGrasp:
    """A top-down grasp in the world frame.

    ``pos`` (3,) the grasp centre on the surface between the jaws (z = that surface's
    height); ``angle`` the opening direction in the table plane, radians from world x,
    wrapped to [-pi/2, pi/2); ``opening`` and ``jaw`` metres. ``valid`` is False (with a
    ``reason``) when the depth image has no reading under the grasp.
    """

    pos: np.ndarray
    angle: float
    opening: float
    jaw: float
    valid: bool = True
    reason: str = ""


def pixel_rays(uv: np.ndarray, K: np.ndarray, world_T_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``uv [..., 2]`` continuous pixels -> (camera centre ``[3]``, world ray directions
    ``[..., 3]``, scaled so that one unit along a ray is one metre of z-depth)."""
    uv = np.asarray(uv, np.float64)
    K = np.asarray(K, np.float64)
    T = np.asarray(world_T_cam, np.float64)
    cam = np.stack([(uv[..., 0] - K[0, 2]) / K[0, 0], (uv[..., 1] - K[1, 2]) / K[1, 1],
                    np.ones(uv.shape[:-1])], -1)
    return T[:3, 3], cam @ T[:3, :3].T


def backproject(uv: np.ndarray, depth: np.ndarray, K: np.ndarray, world_T_cam: np.ndarray) -> np.ndarray:
    """Pixels ``[..., 2]`` with z-depths ``[...]`` (m) -> world points ``[..., 3]``."""
    origin, d = pixel_rays(uv, K, world_T_cam)
    return origin + d * np.asarray(depth, np.float64)[..., None]


def cast_to_height(uv: np.ndarray, z: float, K: np.ndarray, world_T_cam: np.ndarray) -> np.ndarray:
    """Where the rays of pixels ``[..., 2]`` meet the horizontal plane ``z`` (world ``[..., 3]``).

    Rays parallel to the plane (or pointing away) give NaN.
    """
    origin, d = pixel_rays(uv, K, world_T_cam)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (z - origin[2]) / d[..., 2]
    t = np.where(np.isfinite(t) & (t > 0), t, np.nan)
    return origin + d * t[..., None]


def _sample_points(g: np.ndarray, n_open: int = 11, n_jaw: int = 7, core: float = 0.8) -> np.ndarray:
    """Pixels ``[n_open * n_jaw, 2]`` spread over the rectangle (``core`` of its opening)."""
    x, y, w, h, t = (float(v) for v in g[:5])
    u = np.linspace(-core, core, n_open) * w / 2
    v = np.linspace(-1.0, 1.0, n_jaw) * h / 2
    uu, vv = np.meshgrid(u, v)
    c, s = math.cos(t), math.sin(t)
    return np.stack([x + uu * c - vv * s, y + uu * s + vv * c], -1).reshape(-1, 2)


def surface_height(g: np.ndarray, depth: np.ndarray, K: np.ndarray, world_T_cam: np.ndarray,
                   percentile: float = 90.0) -> float:
    """Height (world z) of the top of what lies inside the rectangle; NaN without readings."""
    pts = _sample_points(g)
    hgt, wid = depth.shape
    j = np.floor(pts[:, 0]).astype(int)
    i = np.floor(pts[:, 1]).astype(int)
    inside = (i >= 0) & (i < hgt) & (j >= 0) & (j < wid)
    if not inside.any():
        return float("nan")
    d = np.asarray(depth, np.float64)[i[inside], j[inside]]
    ok = np.isfinite(d) & (d > 0)
    if not ok.any():
        return float("nan")
    centres = np.stack([j[inside][ok] + 0.5, i[inside][ok] + 0.5], -1)
    world = backproject(centres, d[ok], K, world_T_cam)
    return float(np.percentile(world[:, 2], percentile))


def image_grasp_to_world(grasp, depth: np.ndarray, K: np.ndarray, world_T_cam: np.ndarray,
                         *, table_z: float = 0.0) -> WorldGrasp:
    """One image grasp ``(x, y, w, h, theta)`` -> :class:`WorldGrasp` (see module doc).

    ``depth [H, W]`` float metres. Surfaces below the table are read as the table.
    """
    g = np.asarray(grasp, np.float64).reshape(-1)
    if g.shape[0] < 5 or not np.all(np.isfinite(g[:5])):
        return WorldGrasp(np.full(3, np.nan), float("nan"), float("nan"), float("nan"), False,
                          "grasp is not 5 finite numbers")
    z = surface_height(g, depth, K, world_T_cam)
    if not math.isfinite(z):
        return WorldGrasp(np.full(3, np.nan), float("nan"), float("nan"), float("nan"), False,
                          "no depth reading under the grasp")
    z = max(z, table_z)
    corners = grasp_to_corners(g[:5])                                   # [4, 2] Cornell order
    pts = cast_to_height(corners, z, K, world_T_cam)
    if not np.all(np.isfinite(pts)):
        return WorldGrasp(np.full(3, np.nan), float("nan"), float("nan"), float("nan"), False,
                          "grasp rays do not meet the table plane")
    # Corners on the plane, read in the plane's own (x, y) frame: the same fit as for pixels.
    fit = corners_to_grasp(pts[:, :2])
    centre = np.array([fit[0], fit[1], z])
    return WorldGrasp(centre, float(wrap_angle(fit[4])), float(fit[2]), float(fit[3]))


def world_grasp_to_image(pos, angle: float, opening: float, jaw: float, K: np.ndarray,
                         world_T_cam: np.ndarray) -> np.ndarray:
    """Inverse of :func:`image_grasp_to_world` (up to the depth read-out): the image
    rectangle ``[5]`` of a top-down grasp drawn at the height of ``pos``."""
    pos = np.asarray(pos, np.float64)
    a = np.array([math.cos(angle), math.sin(angle), 0.0]) * opening / 2
    b = np.array([-math.sin(angle), math.cos(angle), 0.0]) * jaw / 2
    corners = np.stack([pos - a - b, pos + a - b, pos + a + b, pos - a + b])
    T = np.asarray(world_T_cam, np.float64)
    cam = (corners - T[:3, 3]) @ T[:3, :3]                              # world -> camera
    K = np.asarray(K, np.float64)
    uv = np.stack([K[0, 0] * cam[:, 0] / cam[:, 2] + K[0, 2], K[1, 1] * cam[:, 1] / cam[:, 2] + K[1, 2]], -1)
    return corners_to_grasp(uv)
