"""The device clock: states stamped at the device's measurement, not at their arrival."""

from __future__ import annotations

import numpy as np

from couch_bridge.device_clock import DeviceClock

OFFSET_NS = 1_797_000_000_000_000_000  # host time when the device started


def test_stamps_are_the_measurement_times_plus_the_least_delay() -> None:
    """Frames every 10 ms, delayed 0.2-50 ms at random (a busy host): each stamp is within
    the least delay so far of the true measurement time, and never after the arrival."""
    rng = np.random.default_rng(3)
    clock = DeviceClock()
    errors = []
    for k in range(2000):
        device_us = 10_000 * k
        delay_ns = int(rng.uniform(0.2e6, 50e6))
        arrival = OFFSET_NS + device_us * 1000 + delay_ns
        stamp = clock.stamp_ns(device_us, arrival)
        assert stamp <= arrival
        errors.append(stamp - (OFFSET_NS + device_us * 1000))
    assert max(errors[100:]) < 1e6  # within 1 ms once a quick frame has come by
    assert min(errors) >= 0  # and never before the measurement
    assert clock.restarts == 0


def test_a_slow_drift_is_followed() -> None:
    """The device's clock 100 ppm fast: the window forgets old minima, the error stays small."""
    clock = DeviceClock(window_s=2.0)
    worst = 0.0
    for k in range(6000):  # 60 s
        true_ns = 10_000_000 * k
        device_us = int(true_ns * 1.0001 / 1000)
        arrival = OFFSET_NS + true_ns + 1_000_000  # 1 ms of transport
        stamp = clock.stamp_ns(device_us, arrival)
        worst = max(worst, abs(stamp - (OFFSET_NS + true_ns)))
    assert worst < 2e6  # 100 ppm of a 2 s window is 0.2 ms, plus the 1 ms of transport


def test_a_device_clock_that_jumps_restarts_the_estimate() -> None:
    """A restarted device counts from 0 again; another device's clock is elsewhere: the old
    offset would stamp its states far in the past (or the future)."""
    clock = DeviceClock()
    for k in range(100):
        clock.stamp_ns(10_000 * k + 50_000_000, OFFSET_NS + 10_000_000 * k)
    later = OFFSET_NS + 10_000_000 * 100
    assert clock.stamp_ns(0, later) == later  # back to 0: a new device
    assert clock.restarts == 1
    far = 5_000_000_000_000  # a device whose clock is 5 000 s ahead
    assert clock.stamp_ns(far // 1000, later + 10_000_000) == later + 10_000_000
    assert clock.restarts == 2


def test_reset_forgets_the_link() -> None:
    clock = DeviceClock()
    assert clock.stamp_ns(1_000, OFFSET_NS + 2_000_000) == OFFSET_NS + 2_000_000
    clock.reset()
    assert clock.stamp_ns(1_000, OFFSET_NS + 9_000_000) == OFFSET_NS + 9_000_000
