"""SPC: ``GET /spc`` (the characteristics) and ``GET /spc/{feature_id}`` (one chart).

A characteristic is a feature's deviation along one axis of the design frame (mm), so its
nominal is 0 and its specification limits are -+ the program's tolerance. The chart's points
are the newest ``window`` done cycles (oldest first); the computation is
:func:`cellctl.evaluation.spc.individuals_chart`."""

from __future__ import annotations

import asyncio
import math
from typing import Annotated, Any, Literal

from fastapi import APIRouter, HTTPException, Path, Query, status

from cellctl.evaluation.program import PartProgram
from cellctl.evaluation.spc import individuals_chart
from cellctl.persistence.store import CycleRecord, iso_utc
from cellctl.service.auth import Reader
from cellctl.service.routers.deps import Controller, Store

router = APIRouter(tags=["spc"])

AXES = ("x", "y", "z")
Axis = Literal["x", "y", "z"]


def _program(controller: Any) -> PartProgram:
    program: PartProgram | None = controller.program
    if program is None:
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, detail="no part program loaded")
    return program


@router.get("/spc")
async def characteristics(_: Reader, controller: Controller) -> dict[str, Any]:
    """``{"characteristics": [{"feature_id", "axis", "lsl_mm", "usl_mm"}]}``: every feature x
    axis of the active part program (deviations in mm, nominal 0)."""
    program = _program(controller)
    return {
        "characteristics": [
            {
                "feature_id": f.id,
                "axis": axis,
                "lsl_mm": -float(f.tolerance_mm[i]),
                "usl_mm": float(f.tolerance_mm[i]),
            }
            for f in program.features
            for i, axis in enumerate(AXES)
        ]
    }


def _points(records: list[CycleRecord], feature_id: str, axis: int) -> list[dict[str, Any]]:
    """The chart's points, oldest first: one per done cycle that measured the feature with a
    finite deviation along ``axis``."""
    points = []
    for record in reversed(records):
        feature = next((f for f in record.features if f.get("id") == feature_id), None)
        deviation = None if feature is None else feature.get("deviation_mm")
        if not isinstance(deviation, list) or len(deviation) != 3:
            continue
        value = deviation[axis]
        if not isinstance(value, int | float) or not math.isfinite(value):
            continue
        points.append(
            {
                "cycle_id": record.cycle_id,
                "part_id": record.part_id,
                "finished_at": iso_utc(record.finished_at),
                "value_mm": float(value),
            }
        )
    return points


@router.get(
    "/spc/{feature_id}",
    responses={404: {"description": "unknown feature"}, 422: {"description": "bad axis/window"}},
)
async def chart(
    feature_id: Annotated[str, Path(max_length=64)],
    _: Reader,
    controller: Controller,
    store: Store,
    axis: Annotated[Axis, Query()] = "z",
    window: Annotated[int, Query(ge=2, le=1000)] = 50,
    part_id: Annotated[str | None, Query(max_length=64)] = None,
) -> dict[str, Any]:
    """The individuals chart of the feature's deviation along ``axis`` over the newest
    ``window`` done cycles (of ``part_id`` if given): points, centre, limits, MRbar, sigma
    (MRbar / 1.128), spec limits, Cp, Cpk, trend (mm per cycle), Nelson-rule violations."""
    program = _program(controller)
    try:
        spec = program.feature(feature_id)
    except KeyError:
        raise HTTPException(
            status.HTTP_404_NOT_FOUND,
            detail=f"unknown feature {feature_id!r}; the program has "
            + ", ".join(f.id for f in program.features),
        ) from None
    i = AXES.index(axis)
    records = await asyncio.to_thread(
        store.list_results, part_id=part_id, state="done", limit=window
    )
    points = _points(records, feature_id, i)
    tolerance = float(spec.tolerance_mm[i])
    c = individuals_chart([p["value_mm"] for p in points], lsl=-tolerance, usl=tolerance)
    return {
        "feature_id": feature_id,
        "axis": axis,
        "window": window,
        "n": c.n,
        "points": points,
        "center_mm": c.center,
        "ucl_mm": c.ucl,
        "lcl_mm": c.lcl,
        "mr_bar_mm": c.mr_bar,
        "sigma_mm": c.sigma,
        "lsl_mm": c.lsl,
        "usl_mm": c.usl,
        "cp": c.cp,
        "cpk": c.cpk,
        "trend_mm_per_cycle": c.trend_per_point,
        "violations": [
            {
                "rule": v.rule,
                "index": v.index,
                "cycle_id": points[v.index]["cycle_id"],
                "text": v.text,
            }
            for v in c.violations
        ],
    }
