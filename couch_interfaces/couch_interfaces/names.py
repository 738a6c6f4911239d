"""Topic, service and frame names, and the joints of each couch model.

Plain Python, no ROS imports: this is the table of DESIGN.md in code. Positions of
prismatic joints are in m, of revolute joints in rad.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from couch_interfaces.errors import UnknownModelError
from couch_interfaces.statuses import StatusName

# Frames (IEC 61217). ``table_top`` coincides with ``iec_fixed`` at the zero position.
FRAME_ROOM = 'iec_fixed'
FRAME_TABLE_TOP = 'table_top'

# Topics.
TOPIC_CORRECTION_REQUEST = '/couch/correction_request'
TOPIC_CORRECTION_STATUS = '/couch/correction_status'
TOPIC_SETPOINT = '/couch/setpoint'
TOPIC_REFERENCE_POSE = '/couch/reference_pose'
TOPIC_JOINT_STATES = '/couch/joint_states'
TOPIC_TABLE_TOP_POSE = '/couch/table_top_pose'
TOPIC_TUMOR_POSITION = '/patient/tumor_position'
TOPIC_TRACKING_ERROR = '/couch/tracking_error'
TOPIC_DIAGNOSTICS = '/diagnostics'
TOPIC_CLOCK = '/clock'
#: The controller's arming of a drive (diagnostic_msgs/DiagnosticStatus, authenticated under
#: the room key; ``couch_interfaces.arming``): a drive follows commands only while armed.
TOPIC_DRIVE_ARM = '/couch/drive/arm'

#: The topics that command motion: a replay leaves them out unless they are named, and a
#: drive follows them only from the controller that armed it.
COMMAND_TOPICS = (TOPIC_SETPOINT, TOPIC_REFERENCE_POSE, TOPIC_CORRECTION_REQUEST,
                  TOPIC_DRIVE_ARM)

#: The node names of the suite's drives, which the controller arms by default (an arm names
#: the drives it arms; a drive takes only those naming it).
DRIVE_NODES = ('couch_plant', 'couch_ideal_plant', 'couch_bridge')

# Services. The operator's ones are served by the controller (couch_controller), the one
# authority over motion; the drive's are served by whatever moves the couch (the plant node
# or the serial bridge), which the controller calls and an operator may call directly.
SERVICE_ENABLE = '/couch/enable'
SERVICE_STOP = '/couch/stop'
SERVICE_ESTOP = '/couch/estop'
SERVICE_RESET = '/couch/reset'
SERVICE_DRIVE_STOP = '/couch/drive/stop'
SERVICE_DRIVE_ESTOP = '/couch/drive/estop'
SERVICE_DRIVE_RESET = '/couch/drive/reset'

#: The key of a drive's /diagnostics status (plant node, serial bridge) that says what the
#: drive is doing, one of :class:`DriveState`'s values. The controller follows it: a drive
#: e-stopped on its own (a button on the couch, a direct call) e-stops the controller, and a
#: drive that left an e-stop the controller still holds is e-stopped again.
DRIVE_STATE_KEY = 'drive_state'

#: The key of the same status that counts the resets the drive has taken, as
#: ``<run>:<count>`` (``run`` names this run of the drive, so that a restarted drive is not
#: read as an old one). A reset's answer and the drive's reports travel on different
#: channels; the count lets the controller tell a report from before its reset (dropped)
#: from one after it (followed at once).
DRIVE_RESETS_KEY = 'drive_resets'

#: The controller's /diagnostics statuses, by name: one per correction request and its
#: outcome, the motion state (idle, moving, tracking, faulted, estop; with ``from`` and
#: ``to`` on a change), and the tumour-position gate's refusals. The members of
#: :class:`~couch_interfaces.statuses.StatusName`, where the status protocol lives.
STATUS_CORRECTION = StatusName.CORRECTION
STATUS_MOTION = StatusName.MOTION
STATUS_TUMOUR_INPUT = StatusName.TUMOUR_INPUT


class DriveState(enum.Enum):
    """What a drive reports under :data:`DRIVE_STATE_KEY`."""

    RUNNING = 'running'  # following setpoints and references
    DISABLED = 'disabled'  # powered, not following (a device not enabled yet)
    STOPPED = 'stopped'  # soft-stopped: holding, references refused
    ESTOP = 'estop'  # brakes on, latched until reset
    FAULT = 'fault'  # the drive found a fault of its own
    UNKNOWN = 'unknown'  # no word from the device (link down)


class CouchModel(enum.Enum):
    """The three couch designs of the seed papers."""

    TILT_ROLL = 'tilt_roll'  # Litzenberg et al. 1999
    HEXAPOD = 'hexapod'  # CIVCO Protura, Jöhl et al. 2016
    PPS = 'pps'  # NPTC patient positioner, Flanz et al.

    @classmethod
    def parse(cls, value: str | CouchModel) -> CouchModel:
        """Return the model for a name such as ``'hexapod'``.

        Raises:
            UnknownModelError: for any other name.
        """
        if isinstance(value, cls):
            return value
        try:
            return cls(value)
        except ValueError as err:
            known = ', '.join(m.value for m in cls)
            msg = f'unknown couch model {value!r}; expected one of {known}'
            raise UnknownModelError(msg) from err


#: The models' names, as parameters and command lines give them.
MODEL_NAMES = tuple(model.value for model in CouchModel)


class JointKind(enum.Enum):
    """How a joint moves, which fixes the SI unit of its position."""

    PRISMATIC = 'prismatic'
    REVOLUTE = 'revolute'

    @property
    def unit(self) -> str:
        """The SI unit of a position of this kind: ``'m'`` or ``'rad'``."""
        return 'm' if self is JointKind.PRISMATIC else 'rad'


@dataclass(frozen=True)
class JointSpec:
    """One joint of a couch model."""

    name: str
    kind: JointKind


_P = JointKind.PRISMATIC
_R = JointKind.REVOLUTE

JOINTS: dict[CouchModel, tuple[JointSpec, ...]] = {
    # Pedestal translations, floor turntable, and the two tilt/roll actuator lengths.
    CouchModel.TILT_ROLL: (
        JointSpec('pedestal_x', _P),
        JointSpec('pedestal_y', _P),
        JointSpec('pedestal_z', _P),
        JointSpec('turntable', _R),
        JointSpec('actuator_1', _P),
        JointSpec('actuator_2', _P),
    ),
    # Positions of the six sliding base joints along their guides.
    CouchModel.HEXAPOD: tuple(JointSpec(f'base_leg_{i}', _P) for i in range(1, 7)),
    # The serial chain from the floor to the table top.
    CouchModel.PPS: (
        JointSpec('lateral', _P),
        JointSpec('longitudinal', _P),
        JointSpec('vertical', _P),
        JointSpec('rotation', _R),
        JointSpec('pitch', _R),
        JointSpec('roll', _R),
    ),
}


def joint_specs(model: str | CouchModel) -> tuple[JointSpec, ...]:
    """Return the joints of ``model`` in contract order."""
    return JOINTS[CouchModel.parse(model)]


def joint_names(model: str | CouchModel) -> tuple[str, ...]:
    """Return the joint names of ``model`` in contract order."""
    return tuple(spec.name for spec in joint_specs(model))
