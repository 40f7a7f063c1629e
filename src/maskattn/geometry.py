"""Small rigid-body and camera helpers shared by the synthetic world, stitching and metrics.

Conventions: OpenCV cameras (x right, y down, z forward); poses are camera-to-world 4×4 matrices
(p_world = R p_cam + t, so the camera centre is t); quaternions are (x, y, z, w).

Example::

    >>> import numpy as np
    >>> K = np.array([[100.0, 0, 32], [0, 100.0, 24], [0, 0, 1]])
    >>> pts = backproject(np.full((48, 64), 2.0), K)
    >>> pts.shape, float(pts[24, 32, 2])
    ((48, 64, 3), 2.0)
"""

from __future__ import annotations

import numpy as np

from maskattn.errors import MaskAttnError

__all__ = ["rotation_about", "look_at", "backproject", "transform_points", "project", "quat_from_matrix",
           "matrix_from_quat", "check_poses", "sim3_matrix"]


def rotation_about(axis, angle: float) -> np.ndarray:
    """Rodrigues: the 3×3 rotation by ``angle`` radians about ``axis``."""
    axis = np.asarray(axis, float)
    n = np.linalg.norm(axis)
    if n == 0:
        return np.eye(3)
    x, y, z = axis / n
    K = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * (K @ K)


def look_at(eye, target, down=(0.0, 1.0, 0.0)) -> np.ndarray:
    """Camera-to-world pose of an OpenCV camera at ``eye`` looking at ``target`` (world y is down)."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(np.asarray(down, float), z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], axis=1)
    T[:3, 3] = eye
    return T


def backproject(depth: np.ndarray, K: np.ndarray, cam2world: np.ndarray | None = None) -> np.ndarray:
    """(…, H, W) z-depth → (…, H, W, 3) points, in the camera frame or the world frame if a pose is given."""
    H, W = depth.shape[-2:]
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    x = (u - K[0, 2]) / K[0, 0]
    y = (v - K[1, 2]) / K[1, 1]
    pts = np.stack([x * depth, y * depth, depth], axis=-1)
    return pts if cam2world is None else transform_points(cam2world, pts)


def transform_points(T: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Apply a 4×4 (or a Sim(3) as 4×4 with scaled rotation) to points (…, 3)."""
    return pts @ T[:3, :3].T + T[:3, 3]


def project(pts_world: np.ndarray, K: np.ndarray, cam2world: np.ndarray):
    """World points (N, 3) → pixel coordinates (N, 2) and z-depth (N,) in the camera of ``cam2world``."""
    world2cam = np.linalg.inv(cam2world)
    pc = transform_points(world2cam, pts_world)
    z = pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.stack([K[0, 0] * pc[:, 0] / z + K[0, 2], K[1, 1] * pc[:, 1] / z + K[1, 2]], axis=1)
    return uv, z


def quat_from_matrix(R: np.ndarray) -> np.ndarray:
    """Rotation matrices (…, 3, 3) → unit quaternions (…, 4) as (x, y, z, w), w ≥ 0."""
    R = np.asarray(R, float)
    m = R.reshape(-1, 3, 3)
    out = np.empty((m.shape[0], 4))
    for i, r in enumerate(m):
        tr = np.trace(r)
        if tr > 0:
            s = np.sqrt(tr + 1.0) * 2
            q = [(r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, 0.25 * s]
        elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
            s = np.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2]) * 2
            q = [0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s, (r[2, 1] - r[1, 2]) / s]
        elif r[1, 1] > r[2, 2]:
            s = np.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2]) * 2
            q = [(r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s, (r[0, 2] - r[2, 0]) / s]
        else:
            s = np.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1]) * 2
            q = [(r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s, (r[1, 0] - r[0, 1]) / s]
        q = np.asarray(q) / np.linalg.norm(q)
        out[i] = q if q[3] >= 0 else -q
    return out.reshape(R.shape[:-2] + (4,))


def matrix_from_quat(q: np.ndarray) -> np.ndarray:
    """Quaternions (…, 4) as (x, y, z, w) → rotation matrices (…, 3, 3)."""
    q = np.asarray(q, float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def check_poses(poses: np.ndarray, name: str = "poses", tol: float = 1e-3) -> np.ndarray:
    """Validate (N, 4, 4) rigid poses: finite, bottom row [0 0 0 1], rotation orthonormal with det +1."""
    poses = np.asarray(poses, float)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise MaskAttnError(f"{name} of shape (N, 4, 4)", got=f"shape {poses.shape}")
    if not np.isfinite(poses).all():
        raise MaskAttnError(f"finite {name}", got="NaN or inf entries")
    R = poses[:, :3, :3]
    err = np.abs(R @ np.swapaxes(R, 1, 2) - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(R)
    bad = np.nonzero((err > tol) | (np.abs(det - 1) > tol) | (np.abs(poses[:, 3] - [0, 0, 0, 1]).max(1) > tol))[0]
    if bad.size:
        raise MaskAttnError(f"rigid {name} (orthonormal rotation, det +1, last row 0 0 0 1)",
                            got=f"non-rigid pose at index {int(bad[0])} (orthonormality error {err[bad[0]]:.3g}, det {det[bad[0]]:.3g})",
                            fix="pass camera-to-world SE(3) poses; put scale into a Sim(3), not into the rotation")
    return poses


def sim3_matrix(s: float, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """The 4×4 matrix of x ↦ s R x + t."""
    T = np.eye(4)
    T[:3, :3] = s * np.asarray(R)
    T[:3, 3] = t
    return T
