"""The golden-sample cycle: a proposed calibration beside the active one, and drift alarms."""

from __future__ import annotations

import concurrent.futures
from pathlib import Path

import numpy as np
import pytest

from cellctl.calibration.calfile import Calibration
from cellctl.errors import CalibrationError, MeasurementFileError
from cellctl.evaluation.measurements import write_point_csv
from cellctl.evaluation.program import PartProgram
from cellctl.geometry.gantry_model import PARAMETER_NAMES
from cellctl.sequencer import CellState, Sequencer
from cellctl.sequencer.golden import (
    DEFAULT_DRIFT_LIMIT_MM,
    activate_proposed,
    load_golden_reference,
    run_golden_cycle,
)
from drivers.sim.hardware import SimHardware
from tests.sequencer.conftest import Drivers
from tests.sequencer.truth import true_deviations


async def test_golden_cycle_proposes_a_calibration_and_watches_drift(
    hw: SimHardware,
    drivers: Drivers,
    program: PartProgram,
    calibration: Calibration,
    pool: concurrent.futures.Executor,
    tmp_path: Path,
) -> None:
    d = drivers
    seq = Sequencer(
        d.gantry, d.scara, d.laser, program=program, calibration=calibration, executor=pool
    )
    await seq.home()
    # The engineer's CMM reference file (the simulator's golden sample stands in for the CMM).
    path = tmp_path / "golden.csv"
    write_point_csv(path, {k: hw.world.golden.reference_mm()[k] for k in program.measurement_ids})
    reference = load_golden_reference(path, program)

    hw.load_golden()
    first = await run_golden_cycle(seq, "g-1", reference_mm=reference, name="golden-1")
    assert first.cycle.state == "done" and seq.state is CellState.READY
    assert first.drift_mm is None and not first.drift_alarm
    assert first.deviations_mm is not None and first.proposed is not None
    # The golden sample's evaluated deviations are its true ones (as for any part).
    got = np.array(list(first.deviations_mm.values()))
    assert np.abs(got - true_deviations(hw.truth().part_mm)).max() <= 0.05
    # Proposed beside active, all 13 parameters; nothing activated yet.
    assert [p.name for p in first.parameters] == list(PARAMETER_NAMES)
    for p in first.parameters:
        assert p.active == pytest.approx(getattr(calibration.gantry, p.name))
        assert p.proposed == pytest.approx(getattr(first.proposed.gantry, p.name))
    assert first.rms_after_mm is not None and first.rms_before_mm is not None
    assert first.rms_after_mm <= first.rms_before_mm
    assert seq.calibration is calibration
    assert first.to_json()["proposed"]["name"] == "golden-1"

    # The same sample again: only noise and load scatter, no alarm.
    hw.load_golden()
    second = await run_golden_cycle(
        seq, "g-2", reference_mm=reference, previous_deviations_mm=first.deviations_mm
    )
    assert second.drift_max_mm is not None and second.drift_max_mm < DEFAULT_DRIFT_LIMIT_MM
    assert not second.drift_alarm
    # Against a last run 0.3 mm off in P1 x, the drift is that 0.3 mm: alarm.
    shifted = {k: list(v) for k, v in first.deviations_mm.items()}
    shifted["P1"][0] -= 0.3
    hw.load_golden()
    third = await run_golden_cycle(
        seq, "g-3", reference_mm=reference, previous_deviations_mm=shifted
    )
    assert third.drift_alarm and third.drift_mm is not None
    assert third.drift_mm["P1"][0] == pytest.approx(0.3, abs=0.05)

    # Explicit confirmation activates it.
    assert activate_proposed(seq, first) is first.proposed and seq.calibration is first.proposed
    await seq.close()


async def test_golden_inputs_are_checked(
    hw: SimHardware,
    drivers: Drivers,
    program: PartProgram,
    pool: concurrent.futures.Executor,
    tmp_path: Path,
) -> None:
    d = drivers
    seq = Sequencer(d.gantry, d.scara, d.laser, program=program, executor=pool)
    partial = {k: [0.0, 0.0, 0.0] for k in ("P1", "P2", "P3")}
    with pytest.raises(CalibrationError, match="P4"):
        await run_golden_cycle(seq, "g", reference_mm=partial)
    with pytest.raises(CalibrationError, match="drift_limit_mm"):
        await run_golden_cycle(seq, "g", reference_mm=partial, drift_limit_mm=0.0)
    path = tmp_path / "short.csv"
    write_point_csv(path, {"P1": [1.0, 2.0, 3.0]})
    with pytest.raises(MeasurementFileError, match="P2"):
        load_golden_reference(path, program)
    assert seq.state is CellState.IDLE
    await seq.close()
