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


def cast_to_height(uv: np.ndarray, z, K: np.ndarray, world_T_cam: np.ndarray) -> np.ndarray:
    """Where the rays of pixels ``[..., 2]`` meet the horizontal plane ``z`` (world ``[..., 3]``).

    ``z`` a float, or an array that broadcasts against ``uv[..., 0]`` (one plane per ray).
    Rays parallel to the plane (or pointing away) give NaN.
    """
    origin, d = pixel_rays(uv, K, world_T_cam)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (z - origin[2]) / d[..., 2]
    t = np.where(np.isfinite(t) & (t > 0), t, np.nan)
    return origin + d * t[..., None]


def _sample_points(g: np.ndarray, n_open: int = 11, n_jaw: int = 7, core: float = 0.8) -> np.ndarray:
    """``[N, n_open * n_jaw, 2]`` pixels spread over each of ``[N, 5]`` rectangles (``core``
    of its opening)."""
    x, y, w, h = (g[:, k, None, None] for k in range(4))
    u = np.linspace(-core, core, n_open)[None, None, :] * w / 2          # [N, 1, n_open]
    v = np.linspace(-1.0, 1.0, n_jaw)[None, :, None] * h / 2             # [N, n_jaw, 1]
    # math.cos per grasp, as the per-grasp version did: numpy's vector cos may differ by an ulp
    c = np.array([math.cos(t) for t in g[:, 4]])[:, None, None]
    s = np.array([math.sin(t) for t in g[:, 4]])[:, None, None]
    px, py = x + u * c - v * s, y + u * s + v * c                         # [N, n_jaw, n_open]
    return np.stack([px, py], -1).reshape(len(g), n_open * n_jaw, 2)


def surface_heights(g: np.ndarray, depth: np.ndarray, K: np.ndarray, world_T_cam: np.ndarray,
                    percentile: float = 90.0) -> np.ndarray:
    """``[N]`` height (world z) of the top of what lies inside each of ``[N, 5]`` rectangles;
    NaN without readings."""
    pts = _sample_points(g)                                              # [N, P, 2]
    hgt, wid = depth.shape
    j = np.floor(pts[..., 0]).astype(int)
    i = np.floor(pts[..., 1]).astype(int)
    inside = (i >= 0) & (i < hgt) & (j >= 0) & (j < wid)
    # read the pixels first, then widen: no float64 copy of the whole frame per call
    d = np.asarray(depth)[np.where(inside, i, 0), np.where(inside, j, 0)].astype(np.float64)
    ok = inside & np.isfinite(d) & (d > 0)
    centres = np.stack([j + 0.5, i + 0.5], -1)
    world_z = backproject(centres.reshape(-1, 2), np.where(ok, d, 1.0).reshape(-1), K,
                          world_T_cam)[:, 2].reshape(ok.shape)
    heights = np.full(len(g), np.nan)
    count = ok.sum(axis=1)
    # The percentile of each grasp's own readings. Rows with the same number of readings
    # go in one call (most grasps have all of theirs): numpy's percentile along an axis is
    # its one-row formula applied row by row, so each value is what the row alone gives.
    for c in np.unique(count[count > 0]):
        rows = np.flatnonzero(count == c)
        kept = world_z[rows][ok[rows]].reshape(len(rows), int(c))    # row-major: each row's own
        heights[rows] = np.percentile(kept, percentile, axis=1)
    return heights


_NOT_FINITE = "grasp is not 5 finite numbers"


def image_grasps_to_world(grasps, depth: np.ndarray, K: np.ndarray, world_T_cam: np.ndarray,
                          *, table_z: float = 0.0) -> list[WorldGrasp]:
    """``[N, 5]`` image grasps of one view -> N :class:`WorldGrasp` (see the module doc), in
    one vectorised pass (a benchmark converts thousands per view).

    ``depth [H, W]`` float metres. Surfaces below the table are read as the table. A row
    that is not 5 finite numbers, has no depth reading under it or whose rays miss the
    plane gives an invalid grasp with its reason.
    """
    g = np.asarray(grasps, np.float64)
    if g.ndim != 2 or g.shape[1] < 5:
        raise ValueError(f"grasps must be [N, 5], got shape {g.shape}")
    g = g[:, :5]
    finite = np.isfinite(g).all(axis=1)
    g = np.where(finite[:, None], g, 0.0)
    z = np.full(len(g), np.nan)
    z[finite] = surface_heights(g[finite], depth, K, world_T_cam)
    read = np.isfinite(z)
    z = np.where(read, np.maximum(z, table_z), 0.0)
    corners = grasp_to_corners(g)                                        # [N, 4, 2] Cornell order
    pts = cast_to_height(corners, z[:, None], K, world_T_cam)
    meets = np.isfinite(pts).all(axis=(1, 2))
    # Corners on the plane, read in the plane's own (x, y) frame: the same fit as for pixels.
    fit = corners_to_grasp(np.where(meets[:, None, None], pts, 0.0)[..., :2])
    out = []
    for n in range(len(g)):
        why = (_NOT_FINITE if not finite[n] else "no depth reading under the grasp" if not read[n]
               else "grasp rays do not meet the table plane" if not meets[n] else "")
        if why:
            out.append(WorldGrasp(np.full(3, np.nan), float("nan"), float("nan"), float("nan"), False, why))
        else:
            out.append(WorldGrasp(np.array([fit[n, 0], fit[n, 1], z[n]]), float(wrap_angle(fit[n, 4])),
                                  float(fit[n, 2]), float(fit[n, 3])))
    return out


def image_grasp_to_world(grasp, depth: np.ndarray, K: np.ndarray, world_T_cam: np.ndarray,
                         *, table_z: float = 0.0) -> WorldGrasp:
    """One image grasp ``(x, y, w, h, theta)`` -> :class:`WorldGrasp`
    (:func:`image_grasps_to_world` of one row)."""
    g = np.asarray(grasp, np.float64).reshape(-1)
    if g.shape[0] < 5:
        return WorldGrasp(np.full(3, np.nan), float("nan"), float("nan"), float("nan"), False, _NOT_FINITE)
    return image_grasps_to_world(g[None, :5], depth, K, world_T_cam, table_z=table_z)[0]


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
