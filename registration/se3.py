"""Rigid transforms on SE(3): 4x4 float64 matrices, millimetres, `T_target_source` naming.

Tangent vectors are `xi = (omega, v)`: rotation (rad) first, then translation (mm), as small_gicp orders them.
"""

from __future__ import annotations

import numpy as np

_EPS = 1e-12


def make_T(R: np.ndarray | None = None, t: np.ndarray | None = None) -> np.ndarray:
    """Build a 4x4 transform from a rotation matrix and a translation vector."""
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    if t is not None:
        T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def compose(*Ts: np.ndarray) -> np.ndarray:
    """compose(T_a_b, T_b_c) = T_a_c (left to right, as matrices multiply)."""
    out = np.eye(4)
    for T in Ts:
        out = out @ T
    return out


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform, exact (R^T, -R^T t) rather than a general matrix inverse."""
    R, t = T[:3, :3], T[:3, 3]
    return make_T(R.T, -R.T @ t)


def apply(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Map (N, 3) points by T: p' = R p + t."""
    points = np.asarray(points, dtype=np.float64)
    # einsum, not `points @ R.T`: a (N,3)x(3,3) BLAS call is several times slower here (OpenBLAS core-type setting).
    return np.einsum("ij,nj->ni", T[:3, :3], points) + T[:3, 3]


def hat(w: np.ndarray) -> np.ndarray:
    """Skew-symmetric matrix of a 3-vector (or (..., 3, 3) of a (..., 3) array): hat(w) @ v = w x v."""
    w = np.asarray(w, dtype=np.float64)
    S = np.zeros((*w.shape[:-1], 3, 3))
    S[..., 0, 1], S[..., 0, 2], S[..., 1, 2] = -w[..., 2], w[..., 1], -w[..., 0]
    S[..., 1, 0], S[..., 2, 0], S[..., 2, 1] = w[..., 2], -w[..., 1], w[..., 0]
    return S


def exp_so3(omega: np.ndarray) -> np.ndarray:
    """Rodrigues' formula."""
    omega = np.asarray(omega, dtype=np.float64)
    theta = np.linalg.norm(omega)
    W = hat(omega)
    if theta < 1e-8:
        return np.eye(3) + W + 0.5 * W @ W
    return np.eye(3) + np.sin(theta) / theta * W + (1 - np.cos(theta)) / theta**2 * W @ W


def log_so3(R: np.ndarray) -> np.ndarray:
    """Rotation vector (rad) of R; stable near 0 and near pi."""
    cos_theta = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    theta = np.arccos(cos_theta)
    if theta < 1e-6:
        # First-order: R ~ I + hat(w).
        return np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / 2.0
    if np.pi - theta < 1e-4:
        # Near pi, sin(theta) ~ 0: read the axis from the symmetric part, R + I = 2 a a^T.
        M = (R + np.eye(3)) / 2.0
        axis = M[np.argmax(np.diag(M))]
        axis = axis / np.linalg.norm(axis)
        # Fix the sign from the antisymmetric part where it is still informative.
        w_anti = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
        if np.dot(w_anti, axis) < 0:
            axis = -axis
        return axis * theta
    return theta / (2.0 * np.sin(theta)) * np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])


def _left_jacobian(omega: np.ndarray) -> np.ndarray:
    theta = np.linalg.norm(omega)
    W = hat(omega)
    if theta < 1e-8:
        return np.eye(3) + 0.5 * W + W @ W / 6.0
    return np.eye(3) + (1 - np.cos(theta)) / theta**2 * W + (theta - np.sin(theta)) / theta**3 * W @ W


def exp_se3(xi: np.ndarray) -> np.ndarray:
    """Exponential map of xi = (omega, v) to a 4x4 transform."""
    xi = np.asarray(xi, dtype=np.float64).reshape(6)
    omega, v = xi[:3], xi[3:]
    return make_T(exp_so3(omega), _left_jacobian(omega) @ v)


def log_se3(T: np.ndarray) -> np.ndarray:
    """Logarithm of a 4x4 transform as xi = (omega, v)."""
    omega = log_so3(T[:3, :3])
    v = np.linalg.solve(_left_jacobian(omega), T[:3, 3])
    return np.concatenate([omega, v])


def interpolate(T_a: np.ndarray, T_b: np.ndarray, alpha: float) -> np.ndarray:
    """Geodesic blend: alpha=0 gives T_a, alpha=1 gives T_b; always a proper rigid transform.

    Rotation by slerp on SO(3) and translation linearly: this decoupled blend is what a weighted
    average of two poses should mean for registration (translations in mm blend linearly).
    """
    R_ab = T_a[:3, :3].T @ T_b[:3, :3]
    R = T_a[:3, :3] @ exp_so3(alpha * log_so3(R_ab))
    t = (1.0 - alpha) * T_a[:3, 3] + alpha * T_b[:3, 3]
    return make_T(project_to_so3(R), t)


def max_motion_mm(T_a: np.ndarray, T_b: np.ndarray, extent_mm: float) -> float:
    """Largest point motion (mm) between two poses of a part of the given extent, to first order."""
    d = invert(T_a) @ T_b
    return float(np.linalg.norm(d[:3, 3]) + np.linalg.norm(log_so3(d[:3, :3])) * extent_mm / 2.0)


def project_to_so3(M: np.ndarray) -> np.ndarray:
    """Nearest rotation matrix (Frobenius) with det +1."""
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    return U @ D @ Vt


def is_rigid(T: np.ndarray, atol: float = 1e-6) -> bool:
    """True if T is a proper rigid transform (orthonormal rotation with det +1, last row 0 0 0 1)."""
    T = np.asarray(T)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        return False
    R = T[:3, :3]
    return (
        np.allclose(R.T @ R, np.eye(3), atol=atol)
        and abs(np.linalg.det(R) - 1.0) < atol
        and np.allclose(T[3], [0, 0, 0, 1], atol=atol)
    )


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle of a rotation matrix in degrees, in [0, 180]."""
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


def geodesic_rotation_error_deg(R_est: np.ndarray, R_gt: np.ndarray) -> float:
    """Angle of R_est^T R_gt in degrees: the geodesic distance on SO(3)."""
    return rotation_angle_deg(np.asarray(R_est).T @ np.asarray(R_gt))


def rot_x(deg: float) -> np.ndarray:
    a = np.radians(deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=np.float64)


def rot_y(deg: float) -> np.ndarray:
    a = np.radians(deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=np.float64)


def rot_z(deg: float) -> np.ndarray:
    a = np.radians(deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=np.float64)


def matrix_from_euler_zyx(z_deg: float, y_deg: float, x_deg: float) -> np.ndarray:
    """DCP's convention: R = Rx(x) Ry(y) Rz(z), angles listed (z, y, x) as scipy's 'zyx' (extrinsic)."""
    return rot_x(x_deg) @ rot_y(y_deg) @ rot_z(z_deg)


def euler_zyx_from_matrix(R: np.ndarray) -> np.ndarray:
    """Inverse of matrix_from_euler_zyx: (z, y, x) in degrees, as DCP's `npmat2euler(seq='zyx')` reports."""
    R = np.asarray(R, dtype=np.float64)
    y = np.arcsin(np.clip(R[0, 2], -1.0, 1.0))
    if abs(R[0, 2]) < 1.0 - 1e-9:
        x = np.arctan2(-R[1, 2], R[2, 2])
        z = np.arctan2(-R[0, 1], R[0, 0])
    else:  # gimbal lock: only x - z (or x + z) is defined; put it all on x
        z = 0.0
        x = np.arctan2(R[2, 1], R[1, 1])
    return np.degrees(np.array([z, y, x]))


def random_rotation_per_axis(rng: np.random.Generator, max_deg: float) -> np.ndarray:
    """The paper's (and DCP's) protocol: each Euler angle drawn from U[0, max_deg], R = Rx Ry Rz."""
    z, y, x = rng.uniform(0.0, max_deg, size=3)
    return matrix_from_euler_zyx(z, y, x)


def random_rotation_uniform(rng: np.random.Generator) -> np.ndarray:
    """Uniform (Haar) rotation on SO(3) from a normalised 4-D Gaussian quaternion."""
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    return quaternion_to_matrix(q)


def random_unit_vector(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def rotation_about_axis(axis: np.ndarray, deg: float) -> np.ndarray:
    """Rotation by `deg` degrees about a (not necessarily unit) axis."""
    axis = np.asarray(axis, dtype=np.float64)
    return exp_so3(axis / np.linalg.norm(axis) * np.radians(deg))


def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w), the ROS / Foxglove order, to a rotation matrix."""
    x, y, z, w = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quaternion(R: np.ndarray) -> np.ndarray:
    """Rotation matrix to a unit quaternion (x, y, z, w) with w >= 0."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        w, x, y, z = 0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        w, x, y, z = (R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        w, x, y, z = (R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        w, x, y, z = (R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s
    q = np.array([x, y, z, w])
    q /= np.linalg.norm(q)
    return q if q[3] >= 0 else -q


def as_list(T: np.ndarray) -> list[list[float]]:
    """4x4 nested list, row-major: the JSON form of a transform everywhere in this project."""
    return [[float(v) for v in row] for row in np.asarray(T)]


def from_list(rows) -> np.ndarray:
    """Inverse of as_list, with a shape check."""
    T = np.asarray(rows, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"a transform must be 4x4, got shape {T.shape}")
    return T
