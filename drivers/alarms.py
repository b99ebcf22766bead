"""The alarm tables of the cell's Modbus devices, by device name.

A driver raises the specific exception of an alarm (AxisAlarm, HeartbeatLost, EmergencyStop
...) when the alarm interrupts one of its commands. A caller that only sees the alarm code in a
status block (the latched alarm of an idle device, read before a cycle) gets the same
exception from :func:`alarm_exception`, so the fault it reports is as specific either way.
"""

from __future__ import annotations

from drivers.errors import DeviceFault, DriverError
from drivers.gantry import GANTRY_ALARMS
from drivers.modbus import AlarmInfo, alarm_error
from drivers.scara import SCARA_ALARMS

ALARM_TABLES: dict[str, dict[int, AlarmInfo]] = {"gantry": GANTRY_ALARMS, "scara": SCARA_ALARMS}
"""Device name -> alarm code -> :class:`~drivers.modbus.AlarmInfo` (docs/plc-register-map.md)."""


def alarm_exception(device: str, code: int) -> DriverError:
    """The exception of alarm ``code`` latched in ``device`` ("gantry" or "scara"); a code that
    is not in the device's table is a plain DeviceFault naming it."""
    info = ALARM_TABLES.get(device, {}).get(code)
    if info is None:
        return DeviceFault(f"{device}: alarm {code} (not in the {device}'s alarm table)", code=code)
    return alarm_error(device, info)
