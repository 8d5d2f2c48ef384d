"""Pattern schedules and the hardware executor (see ``docs/hardware.md``).

Schedules (:mod:`.schedule`, :mod:`.build`, :mod:`.formats`), motor-unit assignment
(:mod:`.assign`), the wire protocol (:mod:`.protocol`), the device emulator (:mod:`.emulator`),
device backends (:mod:`.backends`, :mod:`.nidaq`) and the executor (:mod:`.executor`).  This
package never imports an optimizer: controllers are built by the caller and handed in.
"""

from dma_opt.hardware.assign import Assigner, AssignmentSettings, assign_counts
from dma_opt.hardware.build import (
    schedule_from_counts,
    schedule_from_plan,
    schedule_from_trajectory,
)
from dma_opt.hardware.errors import (
    DeviceFault,
    EmergencyStopLatched,
    FrameError,
    LinkError,
    MotorUnitFailed,
    ScheduleError,
    ScheduleFileError,
    WiringError,
)
from dma_opt.hardware.formats import dumps_schedule, load_schedule, loads_schedule, save_schedule
from dma_opt.hardware.schedule import (
    Schedule,
    ScheduleIssue,
    ValidationReport,
    check_schedule,
    describe_actuator,
    validate_schedule,
)

__all__ = [
    "Assigner",
    "AssignmentSettings",
    "DeviceFault",
    "EmergencyStopLatched",
    "FrameError",
    "LinkError",
    "MotorUnitFailed",
    "Schedule",
    "ScheduleError",
    "ScheduleFileError",
    "ScheduleIssue",
    "ValidationReport",
    "WiringError",
    "assign_counts",
    "check_schedule",
    "describe_actuator",
    "dumps_schedule",
    "load_schedule",
    "loads_schedule",
    "save_schedule",
    "schedule_from_counts",
    "schedule_from_plan",
    "schedule_from_trajectory",
    "validate_schedule",
]
