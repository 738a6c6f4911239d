"""What the bridge reports on ``/diagnostics``: one level and message from the link, the
device's state, the latest refusal of a command and the latest refusal of a status.

Pure code, no clock: the refusals' ages are arguments. The level is the worst of
- the link: ``connected`` OK, ``connecting`` and ``degraded`` WARN, ``lost`` ERROR;
- the device, while the link is up: enabled OK, disabled and stopped WARN, e-stopped and
  fault ERROR (a lost link says nothing current about the device: its level is the link's);
- a refusal younger than ``refusal_report_s``: WARN. Older ones age out of the level and the
  message (the node keeps counting them);
- a status refused as implausible or out of order (``couch_bridge.plausibility``): WARN
  while younger than ``refusal_report_s``, as a command's refusal; a run of them long enough
  to be a device fault (``status_fault``): ERROR for as long as it lasts.
"""

from __future__ import annotations

from dataclasses import dataclass

from couch_bridge.link import LinkState
from couch_bridge.messages import DeviceState, fault_names
from couch_interfaces.names import DriveState
from couch_interfaces.statuses import Level

LINK_LEVELS = {LinkState.CONNECTED: Level.OK, LinkState.CONNECTING: Level.WARN,
               LinkState.DEGRADED: Level.WARN, LinkState.LOST: Level.ERROR}
DEVICE_LEVELS = {DeviceState.ENABLED: Level.OK, DeviceState.DISABLED: Level.WARN,
                 DeviceState.STOPPED: Level.WARN, DeviceState.ESTOPPED: Level.ERROR,
                 DeviceState.FAULT: Level.ERROR}
#: Link states in which the device's status stream is current.
LINK_UP = (LinkState.CONNECTED, LinkState.DEGRADED)
#: The device's states as the drive states the controller follows.
DRIVE_STATES = {DeviceState.ENABLED: DriveState.RUNNING, DeviceState.DISABLED: DriveState.DISABLED,
                DeviceState.STOPPED: DriveState.STOPPED, DeviceState.ESTOPPED: DriveState.ESTOP,
                DeviceState.FAULT: DriveState.FAULT}


def drive_state(link: LinkState, device: DeviceState | None) -> DriveState:
    """What the drive is doing, for the controller: the device's state while the link is up
    and the device has reported one, else unknown."""
    if link not in LINK_UP or device is None:
        return DriveState.UNKNOWN
    return DRIVE_STATES[device]


@dataclass(frozen=True)
class Health:
    """The bridge's level and message for ``/diagnostics``."""

    level: Level
    message: str
    refusal_shown: bool  # whether the latest refusal is part of level and message


def bridge_health(link: LinkState, link_reason: str, device: DeviceState | None = None,
                  faults: int = 0, refusal: str = '', refusal_age_s: float | None = None,
                  refusal_report_s: float = 5.0, status_refusal: str = '',
                  status_refusal_age_s: float | None = None, status_fault: str = '') -> Health:
    """The level and message of the bridge.

    Args:
        link: the link state, with ``link_reason`` (the driver's words for it).
        device: the device's last reported state (None: none yet), with its fault bits.
        refusal: the latest refusal (empty: none), ``refusal_age_s`` old.
        refusal_report_s: how long a refusal keeps the level at WARN at least, s.
        status_refusal: the latest status refused (empty: none), ``status_refusal_age_s``
            old; it keeps the level at WARN for ``refusal_report_s``, as ``refusal``.
        status_fault: what makes the status stream a device fault now (empty: nothing).
    """
    level = LINK_LEVELS[link]
    parts = [f'link {link.value}: {link_reason}']
    if link in LINK_UP and device is not None:
        level = max(level, DEVICE_LEVELS[device])
        text = f'device {device.name.lower()}'
        if faults:
            text += f' ({", ".join(fault_names(faults))})'
        parts.append(text)
    shown = False
    if refusal and refusal_age_s is not None and 0.0 <= refusal_age_s < refusal_report_s:
        level = max(level, Level.WARN)
        parts.append(f'{refusal} ({refusal_age_s:.1f} s ago)')
        shown = True
    if status_fault:
        level = max(level, Level.ERROR)
        parts.append(status_fault)
    elif (status_refusal and status_refusal_age_s is not None
          and 0.0 <= status_refusal_age_s < refusal_report_s):
        level = max(level, Level.WARN)
        parts.append(f'{status_refusal} ({status_refusal_age_s:.1f} s ago)')
        shown = True
    return Health(Level(level), '; '.join(parts), shown)
