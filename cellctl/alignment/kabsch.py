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
