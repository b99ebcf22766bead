"""The cell sequencer: state machine, inspection cycle, fault codes, golden-sample cycle.

Drives the hardware only through the :mod:`drivers.base` Protocols. See docs/sequencer.md.
"""

from cellctl.sequencer.cycle import CycleOutcome, MeasureStep, Sequencer, StepProgress, plan_steps
from cellctl.sequencer.faults import (
    FaultCode,
    IllegalTransition,
    ResetRefused,
    SequencerError,
    fault_from_exception,
)
from cellctl.sequencer.state import TRANSITIONS, CellState, check_transition

__all__ = [
    "TRANSITIONS",
    "CellState",
    "CycleOutcome",
    "FaultCode",
    "IllegalTransition",
    "MeasureStep",
    "ResetRefused",
    "Sequencer",
    "SequencerError",
    "StepProgress",
    "check_transition",
    "fault_from_exception",
    "plan_steps",
]
