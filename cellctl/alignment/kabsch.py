"""Weighted least-squares rigid fit by SVD (Kabsch / Arun-Huang-Blostein, with reflection guard).

Minimizes sum_i w_i |R m_i + t - d_i|^2 over proper rotations R and translations t, where m_i
are measured (cell-frame) and d_i design points in mm. Closed form: with weighted centroids
m_bar, d_bar and H = sum_i w_i (m_i - m_bar)(d_i - d_bar)^T = U S V^T,
R = V diag(1, 1, sign det(V U^T)) U^T and t = d_bar - R m_bar. The sign factor keeps R a
rotation when the best orthogonal matrix would be a reflection (noisy, nearly planar data).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cellctl.alignment.pose import check_not_collinear, validate_fit_inputs
from cellctl.alignment.result import FitResult
from cellctl.errors import FitError
from cellctl.geometry.transforms import RigidTransform

FloatArray = NDArray[np.float64]


def _validate_weights(weights: ArrayLike | None, n: int) -> FloatArray:
    if weights is None:
        return np.full(n, 1.0 / n)
    try:
        w = np.array(weights, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise FitError(f"weights must be numeric, got {weights!r:.80}") from exc
    if w.shape != (n,):
        raise FitError(f"weights must have shape ({n},), one per point, got {w.shape}")
    if not np.isfinite(w).all() or (w < 0.0).any():
        raise FitError(f"weights must be finite and >= 0, got {w.tolist()}")
    if np.count_nonzero(w) < 3:
        raise FitError(
            f"at least 3 points need a positive weight to fix a rigid pose, got "
            f"{np.count_nonzero(w)}"
        )
    return w / w.sum()


def _kabsch_core(
    measured: FloatArray, design: FloatArray, w: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Batched closed form: measured (B, N, 3), design (N, 3), normalized w (N,)."""
    m_bar = np.einsum("n,bni->bi", w, measured)
    d_bar = w @ design
    h = np.tensordot(measured - m_bar[:, None, :], (design - d_bar) * w[:, None], axes=([1], [0]))
    u, _, vt = np.linalg.svd(h)
    rot = np.matmul(np.swapaxes(vt, 1, 2), np.swapaxes(u, 1, 2))
    # det(V U^T) = +-1 (scalar triple product of the columns: np.linalg.det's per-matrix LU
    # costs more than the SVD's tail). For -1, V's last column is flipped, turning the
    # reflection into the best proper rotation: V diag(1,1,-1) U^T = V U^T - 2 v3 u3^T.
    det = np.einsum("bi,bi->b", rot[:, :, 0], np.cross(rot[:, :, 1], rot[:, :, 2]))
    flip = det < 0.0
    if flip.any():
        rot[flip] -= 2.0 * vt[flip, 2, :, None] * u[flip, None, :, 2]
    trans = d_bar - np.einsum("bij,bj->bi", rot, m_bar)
    return rot, trans


def fit_kabsch(
    measured_mm: ArrayLike, design_mm: ArrayLike, weights: ArrayLike | None = None
) -> FitResult:
    """Least-squares rigid fit measured -> design (mm), optionally weighted per point.

    ``weights`` (N,) >= 0, at least three positive; they are relative (normalized here).
    FitError on bad shapes, NaN, fewer than 3 points, or collinear points.
    """
    measured, design = validate_fit_inputs(measured_mm, design_mm)
    w = _validate_weights(weights, measured.shape[0])
    if weights is not None:
        used = w > 0.0
        check_not_collinear(design[used], "design_mm points with positive weight")
        check_not_collinear(measured[used], "measured_mm points with positive weight")
    rot, trans = _kabsch_core(measured[None], design, w)
    transform = RigidTransform(rot[0], trans[0])
    return FitResult.from_transform(
        "kabsch", transform, measured, design, iterations=0, converged=True
    )


def kabsch_batch(
    measured_mm: ArrayLike, design_mm: ArrayLike, weights: ArrayLike | None = None
) -> tuple[FloatArray, FloatArray]:
    """Vectorized :func:`fit_kabsch` for B samples (Monte Carlo).

    ``measured_mm`` (B, N, 3), ``design_mm`` (N, 3), mm. Returns rotations (B, 3, 3) and
    translations (B, 3) with ``design ~= measured @ R[b].T + t[b]``. Inputs are checked once
    for shape and finiteness (FitError naming the first bad sample); no per-sample loop.
    """
    try:
        measured = np.asarray(measured_mm, dtype=np.float64)
        design = np.asarray(design_mm, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise FitError("measured_mm and design_mm must be numeric arrays") from exc
    if design.ndim != 2 or design.shape[1] != 3 or design.shape[0] < 3:
        raise FitError(f"design_mm must have shape (N, 3) with N >= 3, got {design.shape}")
    if measured.ndim != 3 or measured.shape[1:] != design.shape:
        raise FitError(
            f"measured_mm must have shape (B, {design.shape[0]}, 3) to match design_mm, "
            f"got {measured.shape}"
        )
    if not np.isfinite(design).all():
        raise FitError("design_mm contains a non-finite value (NaN or inf)")
    finite = np.isfinite(measured).all(axis=(1, 2))
    if not finite.all():
        raise FitError(
            f"measured_mm sample {int(np.argmin(finite))} contains a non-finite value (NaN or inf)"
        )
    check_not_collinear(design, "design_mm points")
    w = _validate_weights(weights, design.shape[0])
    return _kabsch_core(measured, design, w)


def refine_fit_batch(
    measured_mm: ArrayLike,
    design_mm: ArrayLike,
    start: RigidTransform,
    *,
    iterations: int = 3,
) -> tuple[FloatArray, FloatArray]:
    """Least-squares poses of many point sets that lie close to one known fit (Monte Carlo).

    ``measured_mm`` (B, N, 3) are perturbed copies of a point set whose least-squares pose onto
    ``design_mm`` (N, 3) is ``start`` (e.g. the trials of a GUM-S1 Monte Carlo, perturbed by
    ~0.02 mm). Each set's pose is solved by Gauss-Newton from ``start`` with the rotation taken
    about the current centroid, which decouples it from the translation: per step
    tau = -mean(r) and omega = -I^-1 sum(v_i x r_i), with v the centred points, r the residuals
    and I = sum(|v|^2 1 - v v^T) the points' inertia tensor. I of ``start`` is used for every
    step and set: it only scales the step, so the fixed point is still the exact least-squares
    condition sum(v_i x r_i) = 0, and the convergence is linear at the rate of the relative
    change of I (~1e-5 for such perturbations): three steps reach the rounding floor.

    It does the same job as :func:`kabsch_batch` (the tests check agreement to 1e-9 mm), about
    4x faster, because a batch of 3x3 SVDs costs more than a few array products.
    Returns rotations (B, 3, 3) and translations (B, 3): design ~= R @ measured + t.
    """
    measured = np.asarray(measured_mm, dtype=np.float64)
    design = np.asarray(design_mm, dtype=np.float64)
    if measured.ndim != 3 or measured.shape[1:] != design.shape or design.shape[-1] != 3:
        raise FitError(
            f"refine_fit_batch needs measured (B, N, 3) and design (N, 3) with the same N, got "
            f"{measured.shape} and {design.shape}"
        )
    if not np.isfinite(measured).all():
        raise FitError("refine_fit_batch: measured points contain NaN or inf")
    if iterations < 1:
        raise FitError(f"iterations must be >= 1, got {iterations}")
    points = measured @ start.rotation.T + start.translation_mm
    v0 = points.mean(axis=0)  # the mean point set, mapped by start: its inertia serves all
    v0 = v0 - v0.mean(axis=0)
    inertia = np.sum(v0 * v0) * np.eye(3) - v0.T @ v0
    inv = np.linalg.inv(inertia)
    # Component-major layout: p[k] is (N, B) for coordinate k, so every operation runs over
    # long contiguous rows; numpy's per-call overhead on (B, N, 3) arrays with a last axis of
    # 3 made the same algorithm slower than the batched SVD.
    p = np.ascontiguousarray(np.moveaxis(points, (0, 1, 2), (2, 1, 0)))  # (3, N, B)
    d = design.T[:, :, None]  # (3, N, 1)
    b = measured.shape[0]
    rot = np.broadcast_to(start.rotation[:, :, None], (3, 3, b)).copy()  # rot[i, j] is (B,)
    trans = np.broadcast_to(start.translation_mm[:, None], (3, b)).copy()
    for _ in range(iterations):
        centroid = p.mean(axis=1)  # (3, B)
        v = p - centroid[:, None, :]
        r = p - d
        torque = np.stack(
            [
                (v[1] * r[2] - v[2] * r[1]).sum(axis=0),
                (v[2] * r[0] - v[0] * r[2]).sum(axis=0),
                (v[0] * r[1] - v[1] * r[0]).sum(axis=0),
            ]
        )  # (3, B)
        omega = -(inv @ torque)
        tau = -r.mean(axis=1)
        step = _rodrigues_components(omega)  # (3, 3, B)
        # p -> step (p - centroid) + centroid + tau, composed onto the running pose.
        shift = centroid + tau - np.einsum("ijb,jb->ib", step, centroid)
        p = np.einsum("ijb,jnb->inb", step, p) + shift[:, None, :]
        rot = np.einsum("ijb,jkb->ikb", step, rot)
        trans = np.einsum("ijb,jb->ib", step, trans) + shift
    return np.ascontiguousarray(np.moveaxis(rot, 2, 0)), np.ascontiguousarray(trans.T)


def _rodrigues_components(omega: FloatArray) -> FloatArray:
    """Rotation matrices as (3, 3, B) of rotation vectors (3, B) in rad (Rodrigues' formula)."""
    wx, wy, wz = omega
    theta2 = wx * wx + wy * wy + wz * wz
    small = theta2 < 1e-8
    safe2 = np.where(small, 1.0, theta2)
    safe = np.sqrt(safe2)
    # Series of sin(t)/t and (1 - cos t)/t^2 below 1e-4 rad; truncation error below 1e-18.
    s = np.where(small, 1.0 - theta2 / 6.0, np.sin(safe) / safe)
    c = np.where(small, 0.5 - theta2 / 24.0, (1.0 - np.cos(safe)) / safe2)
    return np.array(
        [
            [1.0 - c * (wy * wy + wz * wz), c * wx * wy - s * wz, c * wx * wz + s * wy],
            [c * wx * wy + s * wz, 1.0 - c * (wx * wx + wz * wz), c * wy * wz - s * wx],
            [c * wx * wz - s * wy, c * wy * wz + s * wx, 1.0 - c * (wx * wx + wy * wy)],
        ]
    )
