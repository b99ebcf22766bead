"""Simulation-only routes (mounted only when ``settings.simulation``; absent in ``serve``).

``GET /sim/truth``: the current virtual part's true feature positions (part/design frame, mm)
and the deviations an error-free measurement would report: the true part-frame points put
through the same least-squares rigid fit of the flange points onto their nominals
(:func:`~cellctl.alignment.kabsch.fit_kabsch`; the program's default simplex fit minimizes the
same sum of squares) and the same lower-arm construction
(:func:`~cellctl.geometry.circle.lower_arm_point`). ``POST /sim/part``, ``POST /sim/faults``,
``DELETE /sim/faults`` change the simulated hardware (role plc or above).
``POST /sim/reset-button`` presses the line's reset push-button wired to the simulated gantry
PLC (it latches RESET_REQUEST; the service's watcher, :mod:`cellctl.service.plc_reset`, takes
it like ``POST /reset``).
"""

from __future__ import annotations

from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter, Depends, HTTPException, Request, status
from pydantic import BaseModel, ConfigDict, Field, model_validator

from cellctl.alignment.kabsch import fit_kabsch
from cellctl.evaluation.program import PartProgram
from cellctl.geometry.circle import lower_arm_point
from cellctl.service.auth import Plc, Reader
from drivers.sim.faults import FAULT_NAMES, UnknownFaultError
from drivers.sim.hardware import SimHardware, SimHardwareError
from drivers.sim.world import WorldError

router = APIRouter(prefix="/sim", tags=["simulation"])

Vector3 = Annotated[list[float], Field(min_length=3, max_length=3)]


async def _sim(request: Request) -> SimHardware:
    sim = request.app.state.hardware.sim
    if sim is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, detail="no simulated hardware attached")
    hw: SimHardware = sim
    return hw


async def _program(request: Request) -> PartProgram:
    program: PartProgram = request.app.state.controller.sequencer.program
    return program


Sim = Annotated[SimHardware, Depends(_sim)]
Program = Annotated[PartProgram, Depends(_program)]


def true_deviations(part_mm: dict[str, Any], program: PartProgram) -> list[dict[str, Any]]:
    """Per program feature: ``{"id", "true_mm", "deviation_mm"}`` (mm) from the true points
    in the part frame (``LoadTruth.part_mm``)."""
    flange = program.flange_features
    fit = fit_kabsch(
        np.array([part_mm[f.id] for f in flange]), np.array([f.nominal_mm for f in flange])
    )
    to_design = fit.transform.apply
    out = []
    for f in program.features:
        if f.kind == "flange_point":
            measured = to_design(np.asarray(part_mm[f.id], float))
        else:
            assert f.plane_z_mm is not None  # guaranteed by the program validator
            p1, p2, p3 = (to_design(np.asarray(part_mm[p.id], float)) for p in f.poses)
            measured = lower_arm_point(p1, p2, p3, f.plane_z_mm, f.nominal_mm)
        out.append(
            {
                "id": f.id,
                "true_mm": [float(v) for v in np.asarray(part_mm[f.id], float)],
                "deviation_mm": [float(v) for v in measured - f.nominal_mm],
            }
        )
    return out


@router.get("/truth")
async def truth(_: Reader, sim: Sim, program: Program) -> dict[str, Any]:
    """``{"part_seed", "item", "features": [{"id", "true_mm", "deviation_mm"}]}``."""
    t = sim.truth()
    return {"part_seed": t.seed, "item": t.item, "features": true_deviations(t.part_mm, program)}


class PartRequest(BaseModel):
    """The next part: a seed (random deviations), or explicit deviations (part frame, mm,
    P1..P6; P5/P6 with dz = 0); neither: a fresh seed."""

    model_config = ConfigDict(extra="forbid")
    seed: int | None = Field(default=None, ge=0)
    deviations: dict[str, Vector3] | None = None

    @model_validator(mode="after")
    def _one(self) -> PartRequest:
        if self.seed is not None and self.deviations is not None:
            raise ValueError("give either seed or deviations, not both")
        return self


@router.post("/part")
async def load_part(body: PartRequest, _: Plc, sim: Sim) -> dict[str, Any]:
    """Put a new virtual part on the fixture."""
    try:
        sim.load_part(seed=body.seed, deviations=body.deviations)
    except (SimHardwareError, WorldError, ValueError) as exc:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, detail=str(exc)) from None
    t = sim.truth()
    return {"part_seed": t.seed, "item": t.item}


class FaultRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    fault: str = Field(
        description=f"one of {', '.join(FAULT_NAMES)}",
        json_schema_extra={"enum": list(FAULT_NAMES)},  # the route names an unknown one (422)
    )


@router.post("/faults")
async def inject_fault(body: FaultRequest, _: Plc, sim: Sim) -> dict[str, Any]:
    """Inject one fault of the drivers issue (it stays active until cleared)."""
    try:
        sim.faults.inject(body.fault)
    except UnknownFaultError as exc:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, detail=str(exc)) from None
    return {"active": sorted(sim.faults.snapshot())}


@router.delete("/faults")
async def clear_faults(_: Plc, sim: Sim) -> dict[str, Any]:
    """Clear every injected fault."""
    sim.faults.clear()
    return {"active": sorted(sim.faults.snapshot())}


@router.post("/reset-button")
async def press_reset_button(_: Plc, sim: Sim) -> dict[str, Any]:
    """Press the reset push-button on the simulated gantry PLC: ``{"reset_request": true}``
    (latched until the service acknowledges it; poll /status for the reset's effect)."""
    sim.press_reset_button()
    return {"reset_request": sim.plc.reset_requested}
