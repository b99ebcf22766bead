"""Best fit of measured points to design: Kabsch (SVD), the paper's simplex search, minimax, RPS.

Every fit returns a :class:`FitResult` whose transform maps MEASURED (cell-frame) points into
the DESIGN frame (mm): ``design ~= result.transform.apply(measured)``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal, get_args

from numpy.typing import ArrayLike

from cellctl.alignment.initial_frame import initial_frame_transform
from cellctl.alignment.kabsch import fit_kabsch, kabsch_batch
from cellctl.alignment.minimax import fit_minimax
from cellctl.alignment.result import FitResult
from cellctl.alignment.rps import fit_rps
from cellctl.alignment.simplex import fit_simplex, regular_simplex
from cellctl.errors import FitError

FitMethod = Literal["kabsch", "simplex", "minimax"]
FIT_METHODS: tuple[str, ...] = get_args(FitMethod)

_FITS: dict[str, Callable[[ArrayLike, ArrayLike], FitResult]] = {
    "kabsch": fit_kabsch,
    "simplex": fit_simplex,
    "minimax": fit_minimax,
}


def fit_points(method: str, measured_mm: ArrayLike, design_mm: ArrayLike) -> FitResult:
    """Run the fit named ``method`` ("kabsch", "simplex" or "minimax") measured -> design (mm).

    FitError on an unknown method (and on whatever the chosen fit rejects).
    """
    fit = _FITS.get(method)
    if fit is None:
        raise FitError(f"unknown fit method {method!r}; choose one of {', '.join(FIT_METHODS)}")
    return fit(measured_mm, design_mm)


__all__ = [
    "FIT_METHODS",
    "FitMethod",
    "FitResult",
    "fit_kabsch",
    "fit_minimax",
    "fit_points",
    "fit_rps",
    "fit_simplex",
    "initial_frame_transform",
    "kabsch_batch",
    "regular_simplex",
]
