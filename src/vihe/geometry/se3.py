"""Rigid transforms, quaternions (xyzw), Euler XYZ angles and their 5-degree discretisation.

All functions are batched over leading dimensions and work on CPU and CUDA tensors.
Conventions:

* quaternions are ``(x, y, z, w)``, unit norm, sign-normalised (``w >= 0``; on ``w == 0`` the first
  non-zero of ``x, y, z`` is positive) so that one rotation has one representation;
* Euler angles are *extrinsic* ``xyz`` (scipy's ``"xyz"``): ``R = Rz(c) @ Ry(b) @ Rx(a)`` for
  angles ``(a, b, c)``, with the pitch ``b`` in ``[-pi/2, pi/2]``; this is the convention of
  PerAct and RVT, whose rotation classes we reproduce;
* a pose is ``(..., 7)``: ``[x, y, z, qx, qy, qz, qw]``; a transform matrix is ``(..., 4, 4)``.

The one rotation stack of vihe (the executor and the simulator adapters use it too), hence one
file over 300 lines: about forty small functions that share these conventions.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from vihe.errors import ShapeError

Tensor = torch.Tensor

# Below this |cos(pitch)| the roll and yaw axes coincide (gimbal lock): yaw is set to zero and
# the whole in-plane rotation is given to roll, as scipy does.
_GIMBAL_EPS = 1e-7

GIMBAL_SNAP_DEG = 1.0
"""Rotation targets within this many degrees of pitch +-90 are snapped onto the lock (RVT's
``sensitive_gimble_fix``): close to it roll and yaw are ill-conditioned, so two nearly equal
gripper poses would otherwise get far-apart classes on two axes."""


def _last_dim(name: str, x: Tensor, size: int) -> None:
    if x.shape[-1:] != (size,):
        raise ShapeError(f"{name}: expected a last dimension of {size}, got shape {tuple(x.shape)}")


def _last_two(name: str, x: Tensor, rows: int, cols: int) -> None:
    if x.shape[-2:] != (rows, cols):
        raise ShapeError(f"{name}: expected (..., {rows}, {cols}), got shape {tuple(x.shape)}")


def as_tensor(x, dtype: torch.dtype | None = None, device=None) -> Tensor:
    """``torch.as_tensor`` that keeps floating tensors' dtype and turns the rest into float32."""
    t = torch.as_tensor(x, device=device)
    if dtype is not None:
        return t.to(dtype)
    return t if t.is_floating_point() else t.to(torch.float32)


# ----------------------------------------------------------------------------------- quaternions
def quat_normalize(q: Tensor) -> Tensor:
    """Unit-normalise and sign-normalise quaternions. ``(..., 4) -> (..., 4)``, xyzw."""
    q = as_tensor(q)
    _last_dim("quaternion", q, 4)
    norm = q.norm(dim=-1, keepdim=True)
    if q.device.type == "cpu" and bool((norm < 1e-12).any()):  # no host sync on CUDA
        raise ValueError("quaternion: zero-norm quaternion cannot be normalised")
    return quat_normalize_nocheck(q)


def quat_multiply(a: Tensor, b: Tensor) -> Tensor:
    """Hamilton product ``a * b`` (rotation ``b`` first, then ``a``). ``(..., 4)`` xyzw each."""
    ax, ay, az, aw = as_tensor(a).unbind(-1)
    bx, by, bz, bw = as_tensor(b).unbind(-1)
    return torch.stack(
        (
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ),
        dim=-1,
    )


def quat_conjugate(q: Tensor) -> Tensor:
    """Inverse of a unit quaternion. ``(..., 4) -> (..., 4)``."""
    q = as_tensor(q)
    return torch.cat((-q[..., :3], q[..., 3:]), dim=-1)


def quat_to_matrix(q: Tensor) -> Tensor:
    """Rotation matrices of (not necessarily unit) quaternions. ``(..., 4) -> (..., 3, 3)``."""
    q = as_tensor(q)
    _last_dim("quaternion", q, 4)
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    x, y, z, w = q.unbind(-1)
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    rows = (
        1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy),
        2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx),
        2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy),
    )  # fmt: skip
    return torch.stack(rows, dim=-1).reshape(q.shape[:-1] + (3, 3))


def matrix_to_quat(R: Tensor) -> Tensor:
    """Sign-normalised xyzw quaternions of rotation matrices. ``(..., 3, 3) -> (..., 4)``.

    Shepperd's method: of the four algebraically equivalent formulas, each element uses the one
    with the largest (best-conditioned) square root, so no branch divides by a tiny number.
    """
    R = as_tensor(R)
    _last_two("rotation matrix", R, 3, 3)
    r = R.reshape(R.shape[:-2] + (9,)).unbind(-1)
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = r
    t = torch.stack(
        (
            1 + r00 - r11 - r22,  # 4 x^2
            1 - r00 + r11 - r22,  # 4 y^2
            1 - r00 - r11 + r22,  # 4 z^2
            1 + r00 + r11 + r22,  # 4 w^2
        ),
        dim=-1,
    )
    candidates = torch.stack(
        (
            torch.stack((t[..., 0], r01 + r10, r02 + r20, r21 - r12), -1),
            torch.stack((r01 + r10, t[..., 1], r12 + r21, r02 - r20), -1),
            torch.stack((r02 + r20, r12 + r21, t[..., 2], r10 - r01), -1),
            torch.stack((r21 - r12, r02 - r20, r10 - r01, t[..., 3]), -1),
        ),
        dim=-2,
    )  # (..., 4 candidates, 4 components)
    best = t.argmax(dim=-1, keepdim=True)
    q = torch.gather(candidates, -2, best.unsqueeze(-1).expand(best.shape[:-1] + (1, 4))).squeeze(-2)
    return quat_normalize_nocheck(q)


def quat_normalize_nocheck(q: Tensor) -> Tensor:
    """:func:`quat_normalize` without the zero-norm check (no host synchronisation on CUDA)."""
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    x, y, z, w = q.unbind(-1)
    key = torch.where(w != 0, w, torch.where(x != 0, x, torch.where(y != 0, y, z)))
    return torch.where(key.unsqueeze(-1) < 0, -q, q)


def quat_apply(q: Tensor, v: Tensor) -> Tensor:
    """Rotate vectors by quaternions. ``(..., 4), (..., 3) -> (..., 3)``."""
    return (quat_to_matrix(q) @ as_tensor(v).unsqueeze(-1)).squeeze(-1)


def rotation_angle(R_a: Tensor, R_b: Tensor) -> Tensor:
    """Geodesic angle in radians between rotation matrices. ``(..., 3, 3) x2 -> (...)``."""
    rel = R_a.transpose(-1, -2) @ R_b
    cos = ((rel.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1.0, 1.0)
    return torch.acos(cos)


def quat_angle(q_a: Tensor, q_b: Tensor) -> Tensor:
    """Geodesic angle in radians between unit quaternions. ``(..., 4) x2 -> (...)``."""
    dot = (as_tensor(q_a) * as_tensor(q_b)).sum(-1).abs().clamp(max=1.0)
    return 2 * torch.acos(dot)


def quat_slerp(q0: Tensor, q1: Tensor, t: float | Tensor) -> Tensor:
    """Spherical interpolation along the shorter arc; sign-normalised. ``(..., 4) x2, t -> (..., 4)``."""
    q0, q1 = quat_normalize(q0), quat_normalize(as_tensor(q1, dtype=as_tensor(q0).dtype))
    dot = (q0 * q1).sum(-1, keepdim=True)
    q1, dot = torch.where(dot < 0, -q1, q1), dot.abs()
    t = torch.as_tensor(t, dtype=q0.dtype, device=q0.device)
    theta = torch.acos(dot.clamp(max=1.0))
    near = dot > 0.9995  # nearly equal: the linear blend, normalised, avoids dividing by sin(~0)
    sin = torch.sin(theta).clamp_min(1e-12)
    slerp = (torch.sin((1 - t) * theta) * q0 + torch.sin(t * theta) * q1) / sin
    return quat_normalize_nocheck(torch.where(near, q0 + t * (q1 - q0), slerp))


def xyzw_to_wxyz(q):
    """Reorder quaternions ``xyzw -> wxyz`` (SAPIEN's, mplib's order). Arrays or tensors, ``(..., 4)``."""
    return q[..., [3, 0, 1, 2]]


def wxyz_to_xyzw(q, sign_normalise: bool = True):
    """Reorder quaternions ``wxyz -> xyzw`` (ours), with ``w >= 0`` unless ``sign_normalise`` is off."""
    out = q[..., [1, 2, 3, 0]]
    if not sign_normalise:
        return out
    flip = out[..., 3:4] < 0
    return torch.where(flip, -out, out) if torch.is_tensor(out) else np.where(flip, -out, out)


# ------------------------------------------------------------------------------------- Euler XYZ
def _axis_rotation(axis: int, angle: Tensor) -> Tensor:
    c, s = torch.cos(angle), torch.sin(angle)
    one, zero = torch.ones_like(angle), torch.zeros_like(angle)
    if axis == 0:
        m = (one, zero, zero, zero, c, -s, zero, s, c)
    elif axis == 1:
        m = (c, zero, s, zero, one, zero, -s, zero, c)
    else:
        m = (c, -s, zero, s, c, zero, zero, zero, one)
    return torch.stack(m, -1).reshape(angle.shape + (3, 3))


def euler_to_matrix(euler: Tensor) -> Tensor:
    """Extrinsic xyz Euler angles (radians) to rotation matrices. ``(..., 3) -> (..., 3, 3)``."""
    euler = as_tensor(euler)
    _last_dim("euler", euler, 3)
    a, b, c = euler.unbind(-1)
    return _axis_rotation(2, c) @ _axis_rotation(1, b) @ _axis_rotation(0, a)


def matrix_to_euler(R: Tensor, snap_deg: float = 0.0) -> Tensor:
    """Rotation matrices to extrinsic xyz Euler angles in radians. ``(..., 3, 3) -> (..., 3)``.

    Roll and yaw lie in ``(-pi, pi]``, pitch in ``[-pi/2, pi/2]``. At gimbal lock (pitch = +-90
    degrees) roll and yaw turn about the same axis; yaw is then 0 and roll carries the rotation.
    ``snap_deg > 0`` treats every pitch within that many degrees of +-90 as locked (pitch set to
    exactly +-90; the result is then within about ``snap_deg`` of ``R``). Computed in float64 so
    that angles stay exact close to the lock.
    """
    R = as_tensor(R)
    _last_two("rotation matrix", R, 3, 3)
    dtype = R.dtype
    R = R.double() if R.device.type != "mps" else R
    r00, r10, r20 = R[..., 0, 0], R[..., 1, 0], R[..., 2, 0]
    cos_b = torch.sqrt(r00 * r00 + r10 * r10)
    pitch = torch.atan2(-r20, cos_b)
    locked = cos_b < max(_GIMBAL_EPS, math.sin(math.radians(snap_deg)))
    pitch = torch.where(locked, torch.copysign(torch.full_like(pitch, torch.pi / 2), pitch), pitch)
    roll = torch.where(locked, torch.atan2(-R[..., 1, 2], R[..., 1, 1]), torch.atan2(R[..., 2, 1], R[..., 2, 2]))
    yaw = torch.where(locked, torch.zeros_like(pitch), torch.atan2(r10, r00))
    return torch.stack((roll, pitch, yaw), -1).to(dtype)


def quat_to_euler(q: Tensor) -> Tensor:
    """xyzw quaternions to extrinsic xyz Euler angles (radians). ``(..., 4) -> (..., 3)``."""
    return matrix_to_euler(quat_to_matrix(as_tensor(q).double())).to(as_tensor(q).dtype)


def euler_to_quat(euler: Tensor) -> Tensor:
    """Extrinsic xyz Euler angles (radians) to xyzw quaternions. ``(..., 3) -> (..., 4)``."""
    return matrix_to_quat(euler_to_matrix(euler))


# ------------------------------------------------------------------------------ rotation classes
def euler_to_bins(euler: Tensor, resolution_deg: float = 5.0) -> Tensor:
    """Discretise extrinsic xyz Euler angles (radians) into ``360 / resolution`` classes per axis.

    As PerAct/RVT: ``bin = round((deg + 180) / resolution) mod n_bins``, so bin 0 is -180 degrees
    and the wrap-around at +180 lands in bin 0 as well. ``(..., 3) float -> (..., 3) int64``.
    """
    n_bins = bins_per_axis(resolution_deg)
    deg = torch.rad2deg(as_tensor(euler).double()) + 180.0
    return torch.round(deg / resolution_deg).long().remainder(n_bins)


def bins_to_euler(bins: Tensor, resolution_deg: float = 5.0) -> Tensor:
    """Centre angle (radians, in ``[-pi, pi)``) of each rotation class. ``(..., 3) int -> (..., 3)``."""
    bins = torch.as_tensor(bins)
    return torch.deg2rad(bins.double() * resolution_deg - 180.0).float()


def bins_circular_mean(logits: Tensor, resolution_deg: float = 5.0) -> Tensor:
    """Expected angle (radians, ``(-pi, pi]``) of each axis's class distribution: the circular mean
    of the bin centres weighted by ``softmax(logits)``. ``(..., 3, n_bins) -> (..., 3)``.

    Unlike the argmax it moves by less than a bin when the distribution is broad and symmetric
    about a bin (the answer stays that bin's centre), and between bins when two share the mass.
    """
    logits = as_tensor(logits)
    n_bins = bins_per_axis(resolution_deg)
    if logits.shape[-1] != n_bins:
        raise ShapeError(f"rotation logits: expected {n_bins} classes at {resolution_deg} deg, got {logits.shape[-1]}")
    centres = torch.deg2rad(torch.arange(n_bins, dtype=torch.float64, device=logits.device) * resolution_deg - 180.0)
    p = logits.double().softmax(-1)
    return torch.atan2((p * centres.sin()).sum(-1), (p * centres.cos()).sum(-1)).float()


def span_bins(euler: Tensor, n_bins: int, span_deg: float) -> Tensor:
    """Discretise angles (radians) into ``n_bins`` classes over ``[-span/2, span/2)`` per axis, for
    rotations known to be small (a refinement stage's correction). Bin ``n_bins // 2`` is centred
    on 0; angles beyond the span take the edge class. ``span_deg=360`` is :func:`euler_to_bins`.
    ``(..., 3) float -> (..., 3) int64``."""
    if span_deg >= 360.0:
        return euler_to_bins(euler, 360.0 / n_bins)
    width = span_deg / n_bins
    deg = torch.rad2deg(as_tensor(euler).double()) + span_deg / 2
    return torch.round(deg / width).long().clamp(0, n_bins - 1)


def span_bins_to_euler(bins: Tensor, n_bins: int, span_deg: float) -> Tensor:
    """Centre angle (radians) of each class of :func:`span_bins`. ``(..., 3) int -> (..., 3)``."""
    if span_deg >= 360.0:
        return bins_to_euler(bins, 360.0 / n_bins)
    return torch.deg2rad(torch.as_tensor(bins).double() * (span_deg / n_bins) - span_deg / 2).float()


def span_bins_mean(logits: Tensor, span_deg: float) -> Tensor:
    """Expected angle (radians) of each axis's class distribution over :func:`span_bins`' classes:
    the circular mean (:func:`bins_circular_mean`) for the full circle, else the plain expectation
    of the bin centres (the span does not wrap). ``(..., 3, n_bins) -> (..., 3)``."""
    logits = as_tensor(logits)
    n_bins = logits.shape[-1]
    if span_deg >= 360.0:
        return bins_circular_mean(logits, 360.0 / n_bins)
    centres = span_bins_to_euler(torch.arange(n_bins, device=logits.device), n_bins, span_deg).double()
    return (logits.double().softmax(-1) * centres).sum(-1).float()


def span_bins_soft(euler: Tensor, n_bins: int, span_deg: float, sigma_deg: float) -> Tensor:
    """Soft rotation targets: per axis, a Gaussian of std ``sigma_deg`` over the angular distance
    from the angle to each class centre of :func:`span_bins` (wrapped for the full circle),
    normalised to sum to 1. A near miss then costs less than a far one, as the translation
    heatmap's Gaussian targets do for pixels. ``(..., 3)`` radians ``-> (..., 3, n_bins)`` float32."""
    euler = as_tensor(euler).double()
    centres = span_bins_to_euler(torch.arange(n_bins, device=euler.device), n_bins, span_deg).double()
    diff = euler[..., None] - centres
    if span_deg >= 360.0:
        diff = torch.remainder(diff + math.pi, 2 * math.pi) - math.pi
    logw = -0.5 * (torch.rad2deg(diff) / sigma_deg) ** 2
    return torch.softmax(logw, -1).float()


def quat_to_bins(q: Tensor, resolution_deg: float = 5.0, snap_deg: float = GIMBAL_SNAP_DEG) -> Tensor:
    """xyzw quaternions to rotation classes (pitch snapped at the lock). ``(..., 4) -> (..., 3)`` int64."""
    return matrix_to_bins(quat_to_matrix(as_tensor(q).double()), resolution_deg, snap_deg)


def matrix_to_bins(R: Tensor, resolution_deg: float = 5.0, snap_deg: float = GIMBAL_SNAP_DEG) -> Tensor:
    """Rotation matrices to rotation classes, pitch snapped within ``snap_deg`` of the lock.
    ``(..., 3, 3) -> (..., 3)`` int64."""
    return euler_to_bins(matrix_to_euler(as_tensor(R).double(), snap_deg), resolution_deg)


def bins_to_quat(bins: Tensor, resolution_deg: float = 5.0) -> Tensor:
    """Rotation classes to sign-normalised xyzw quaternions. ``(..., 3) int -> (..., 4)``."""
    return euler_to_quat(bins_to_euler(bins, resolution_deg).double()).float()


def bins_per_axis(resolution_deg: float) -> int:
    n = 360.0 / resolution_deg
    if abs(n - round(n)) > 1e-9:
        raise ValueError(f"rotation resolution {resolution_deg} deg does not divide 360")
    return round(n)


# ----------------------------------------------------------------------------------------- poses
def pose_to_matrix(pose: Tensor) -> Tensor:
    """``[x, y, z, qx, qy, qz, qw]`` poses to homogeneous transforms. ``(..., 7) -> (..., 4, 4)``."""
    pose = as_tensor(pose)
    _last_dim("pose", pose, 7)
    T = torch.zeros(pose.shape[:-1] + (4, 4), dtype=pose.dtype, device=pose.device)
    T[..., :3, :3] = quat_to_matrix(pose[..., 3:])
    T[..., :3, 3] = pose[..., :3]
    T[..., 3, 3] = 1
    return T


def matrix_to_pose(T: Tensor) -> Tensor:
    """Homogeneous transforms to ``[x, y, z, qx, qy, qz, qw]``. ``(..., 4, 4) -> (..., 7)``."""
    T = as_tensor(T)
    _last_two("transform", T, 4, 4)
    return torch.cat((T[..., :3, 3], matrix_to_quat(T[..., :3, :3])), dim=-1)


def make_transform(R: Tensor, t: Tensor) -> Tensor:
    """Assemble ``(..., 3, 3)`` rotations and ``(..., 3)`` translations into ``(..., 4, 4)``."""
    R, t = as_tensor(R), as_tensor(t)
    shape = torch.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    T = torch.zeros(shape + (4, 4), dtype=R.dtype, device=R.device)
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1
    return T


def invert_transform(T: Tensor) -> Tensor:
    """Inverse of rigid transforms, using ``R^T`` (exact for rotations). ``(..., 4, 4)``."""
    T = as_tensor(T)
    _last_two("transform", T, 4, 4)
    R_inv = T[..., :3, :3].transpose(-1, -2)
    return make_transform(R_inv, -(R_inv @ T[..., :3, 3:]).squeeze(-1))


def compose_poses(a: Tensor, b: Tensor) -> Tensor:
    """Pose of ``a @ b`` (``b`` expressed in the frame of ``a``). ``(..., 7) x2 -> (..., 7)``."""
    a, b = as_tensor(a), as_tensor(b)
    t = a[..., :3] + quat_apply(a[..., 3:], b[..., :3])
    return torch.cat((t, quat_normalize_nocheck(quat_multiply(a[..., 3:], b[..., 3:]))), -1)


def invert_pose(p: Tensor) -> Tensor:
    """Inverse of ``(..., 7)`` poses."""
    p = as_tensor(p)
    q_inv = quat_conjugate(p[..., 3:])
    return torch.cat((-quat_apply(q_inv, p[..., :3]), quat_normalize_nocheck(q_inv)), -1)


def transform_points(T: Tensor, points: Tensor) -> Tensor:
    """Apply ``(..., 4, 4)`` transforms to ``(..., N, 3)`` points (broadcast over leading dims)."""
    T, points = as_tensor(T), as_tensor(points)
    _last_two("transform", T, 4, 4)
    _last_dim("points", points, 3)
    return points @ T[..., :3, :3].transpose(-1, -2) + T[..., None, :3, 3]


def rotation_6d_to_matrix(x: Tensor) -> Tensor:
    """Zhou et al. (2019)'s continuous 6D rotation: two 3-vectors ``x = (a1, a2)`` made
    orthonormal by Gram-Schmidt; they are the matrix's first two columns, the third is their cross
    product. ``(1, 0, 0, 0, 1, 0)`` is the identity. ``(..., 6) -> (..., 3, 3)``."""
    x = as_tensor(x)
    _last_dim("rotation_6d", x, 6)
    b1 = torch.nn.functional.normalize(x[..., :3], dim=-1, eps=1e-6)
    a2 = x[..., 3:]
    b2 = torch.nn.functional.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1, eps=1e-6)
    return torch.stack((b1, b2, torch.linalg.cross(b1, b2, dim=-1)), -1)


def geodesic_angle(R_a: Tensor, R_b: Tensor) -> Tensor:
    """Geodesic angle in radians between rotation matrices, differentiable everywhere:
    ``atan2(sin, cos)`` of the relative rotation ``A = R_a^T R_b`` with ``sin`` the norm of the
    axis vector of ``(A - A^T) / 2`` and ``cos = (tr A - 1) / 2``. :func:`rotation_angle`'s
    ``acos`` has an infinite slope at 0 (and loses precision near it); here the gradient at
    ``R_a == R_b`` is finite (0) and small angles keep their digits. ``(..., 3, 3) x2 -> (...)``."""
    A = as_tensor(R_a).transpose(-1, -2) @ as_tensor(R_b)
    axis = torch.stack((A[..., 2, 1] - A[..., 1, 2], A[..., 0, 2] - A[..., 2, 0], A[..., 1, 0] - A[..., 0, 1]), -1)
    cos = (A.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2
    return torch.atan2(torch.linalg.vector_norm(axis, dim=-1) / 2, cos)
