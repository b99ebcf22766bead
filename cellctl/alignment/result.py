"""The outcome of a best fit of measured points onto their design (nominal) positions."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from cellctl.geometry.transforms import RigidTransform

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class FitResult:
    """A fitted pose and the deviations it leaves.

    ``transform`` maps MEASURED (cell-frame) points into the DESIGN frame,
    ``design ~= transform.apply(measured)``. ``deviations_mm`` (N, 3) is
    ``transform.apply(measured) - design`` in the design frame, ``rms_mm`` the root mean
    square and ``max_mm`` the largest of the N point distances |deviation_i| (mm).
    ``iterations`` counts optimizer iterations (0 for closed-form Kabsch), ``converged`` is
    the optimizer's own verdict.
    """

    method: str
    transform: RigidTransform
    deviations_mm: FloatArray
    rms_mm: float
    max_mm: float
    iterations: int
    converged: bool

    @classmethod
    def from_transform(
        cls,
        method: str,
        transform: RigidTransform,
        measured_mm: FloatArray,
        design_mm: FloatArray,
        *,
        iterations: int,
        converged: bool,
    ) -> FitResult:
        """Compute deviations, rms and max for ``transform`` applied to ``measured_mm``."""
        dev = transform.apply(measured_mm) - design_mm
        dist = np.linalg.norm(dev, axis=1)
        dev.setflags(write=False)
        return cls(
            method=method,
            transform=transform,
            deviations_mm=dev,
            rms_mm=float(np.sqrt(np.mean(dist * dist))),
            max_mm=float(dist.max()),
            iterations=int(iterations),
            converged=bool(converged),
        )

    @property
    def distances_mm(self) -> FloatArray:
        """Point distances |deviation_i| (mm), shape (N,)."""
        return np.asarray(np.linalg.norm(self.deviations_mm, axis=1), dtype=np.float64)
