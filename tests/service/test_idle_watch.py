"""A latched alarm or an e-stop while the cell waits for a part takes it out of ready at once,
with the specific fault code (not at the next trigger, and not as a generic PLC fault); reset
returns it to ready once the cause is cleared. Neither the door opened between parts nor
communication trouble faults an idle cell (the links view shows a link; a cycle triggered with
the door open faults at its own interlock check)."""

from __future__ import annotations

import asyncio

import pytest

from cellctl.sequencer.faults import FaultCode
from drivers.sim.hardware import SimHardware
from tests.service.conftest import Service, wait_status

PLC = {"Authorization": "Bearer sim-plc-token"}


@pytest.mark.parametrize(
    ("fault", "code", "state"),
    [
        ("axis_alarm", FaultCode.AXIS_ALARM, "fault"),
        ("estop", FaultCode.ESTOP, "estop"),
        ("scara_fault", FaultCode.SCARA_FAULT, "fault"),
    ],
)
async def test_alarm_while_idle_leaves_ready_with_its_code(
    service: Service, sim: SimHardware, fault: str, code: FaultCode, state: str
) -> None:
    c = service.client
    sim.faults.inject(fault)
    try:
        status = await wait_status(c, lambda s: not s["ready"], timeout_s=10)
        assert status["state"] == state, status
        assert status["fault_code"] == int(code), status
        assert status["cycle_id"] is None
        r = await c.post("/api/v1/cycles", json={"part_id": "IDLE-1"}, headers=PLC)
        assert r.status_code == 409, r.text
    finally:
        sim.faults.clear()
    r = await c.post("/api/v1/reset", headers=PLC)
    assert r.status_code == 202, r.text
    status = await wait_status(c, lambda s: s["ready"], timeout_s=30)
    assert status["fault_code"] == 0


async def test_a_silent_plc_while_idle_does_not_fault_the_cell(
    service: Service, sim: SimHardware
) -> None:
    c = service.client
    sim.faults.inject("plc_silent")
    try:
        # several idle checks time out meanwhile (IDLE_CHECK_PERIOD_S = 0.5 s)
        for _ in range(6):
            r = await c.get("/api/v1/status")
            assert r.status_code == 200
            assert r.json()["fault_code"] == 0, r.json()
            await asyncio.sleep(0.5)
    finally:
        sim.faults.clear()
    status = await wait_status(c, lambda s: s["ready"], timeout_s=10)
    assert status["state"] == "ready"


async def test_door_opened_between_parts_does_not_fault_the_idle_cell(
    service: Service, sim: SimHardware
) -> None:
    c = service.client
    sim.faults.inject("door_open")
    try:
        for _ in range(4):  # several idle checks (IDLE_CHECK_PERIOD_S = 0.5 s)
            await asyncio.sleep(0.5)
            status = (await c.get("/api/v1/status")).json()
            assert status["state"] == "ready" and status["fault_code"] == 0, status
        # a cycle triggered with the door open faults at its interlock check, no decision
        r = await c.post("/api/v1/cycles", json={"part_id": "DOOR-1"}, headers=PLC)
        assert r.status_code == 202, r.text
        cycle_id = r.json()["cycle_id"]
        status = await wait_status(c, lambda s: s["last_cycle_id"] == cycle_id)
        assert status["fault_code"] == int(FaultCode.DOOR_OPEN) and status["last_decision"] is None
    finally:
        sim.faults.clear()
    assert (await c.post("/api/v1/reset", headers=PLC)).status_code == 202
    await wait_status(c, lambda s: s["ready"], timeout_s=30)
