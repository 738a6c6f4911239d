"""Jöhl et al.'s identification chirp, run on the plant faster than real time, and its analysis.

The chirp is a sine whose frequency rises linearly from f0 to f1 over the duration
(0.01 → 1 Hz in 200 s, 10 mm in the paper), commanded as a table-top pose reference in the
longitudinal direction (+Y), the vertical one (+Z), or both at once. The analysis follows
the paper:

- speeds and accelerations: each signal is fitted at each sample with a linear and a
  quadratic polynomial over a 0.5 s window (Savitzky–Golay filters, which are exactly
  those local least-squares fits); the first derivative of the linear fit is the speed,
  the second of the quadratic fit the acceleration; the maxima are reported;
- Bode diagrams: around each analysis frequency the output is fitted by least squares with
  a·sin θ(t) + b·cos θ(t) + c + d·t over about two periods, θ(t) the chirp's own phase; the
  gain is |a + i·b| / A and the phase arg(a + i·b) (negative: lag).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from scipy.signal import savgol_filter

from couch_sim.plant.core import Plant, PlantParameters

Direction = Literal['longitudinal', 'vertical', 'both']
DIRECTIONS: tuple[Direction, ...] = ('longitudinal', 'vertical', 'both')

#: Record every this many steps (after a kinematics refresh, when the pose is exact).
RECORD_EVERY_STEPS = 4
#: The paper's fit window for speeds and accelerations, s.
FIT_WINDOW_S = 0.5


@dataclass(frozen=True)
class Chirp:
    """A linear chirp r(t) = A·sin θ(t), θ = 2π(f0·t + (f1 - f0)·t²/(2·T))."""

    amplitude_m: float = 0.01
    f0_hz: float = 0.01
    f1_hz: float = 1.0
    duration_s: float = 200.0

    def phase(self, t_s: np.ndarray) -> np.ndarray:
        """θ(t), rad."""
        rate = (self.f1_hz - self.f0_hz) / self.duration_s
        theta: np.ndarray = 2.0 * math.pi * (self.f0_hz * t_s + 0.5 * rate * t_s * t_s)
        return theta

    def frequency(self, t_s: np.ndarray | float) -> np.ndarray | float:
        """Instantaneous frequency, Hz."""
        return self.f0_hz + (self.f1_hz - self.f0_hz) * np.asarray(t_s) / self.duration_s

    def time_of(self, f_hz: float) -> float:
        """When the chirp passes ``f_hz``, s."""
        return (f_hz - self.f0_hz) * self.duration_s / (self.f1_hz - self.f0_hz)


@dataclass(frozen=True)
class ChirpRun:
    """What the plant did during a chirp, sampled every ``RECORD_EVERY_STEPS`` steps."""

    direction: Direction
    chirp: Chirp
    t_s: np.ndarray  # (k,)
    reference_m: np.ndarray  # (k,) the chirp signal commanded
    platform_m: np.ndarray  # (k, 3) platform position in iec_fixed
    joints_m: np.ndarray  # (k, 6) base-leg positions
    extension_rad: np.ndarray  # (k,)
    real_time_factor: float


def _axes(direction: Direction) -> tuple[int, ...]:
    return {'longitudinal': (1,), 'vertical': (2,), 'both': (1, 2)}[direction]


def run_chirp(params: PlantParameters, direction: Direction, chirp: Chirp = Chirp()) -> ChirpRun:
    """Drive a plant with the chirp as a pose reference, 1 ms steps, as fast as it goes.

    The poses are converted to joint references in one batch (the plant's own reference
    conversion, ``inverse_batch``, to rounding), and the platform pose is read from the
    hexapod's refresh, exact every ``RECORD_EVERY_STEPS`` steps: the per-step inverse
    kinematics and forward kinematics in Python took most of a chirp's time.
    """
    plant = Plant(params)
    dt = params.step_s
    steps = int(round(chirp.duration_s / dt))
    axes = _axes(direction)
    t_all = np.arange(1, steps + 1) * dt
    signal = chirp.amplitude_m * np.sin(chirp.phase(t_all))
    poses = np.broadcast_to(np.eye(4), (steps, 4, 4)).copy()
    for axis in axes:
        poses[:, axis, 3] = signal
    references = plant.kinematics.inverse_batch(poses)
    records = steps // RECORD_EVERY_STEPS
    out_t = np.empty(records)
    out_ref = np.empty(records)
    out_platform = np.empty((records, 3))
    out_joints = np.empty((records, 6))
    out_ext = np.empty(records)
    exact = params.refresh_steps == RECORD_EVERY_STEPS and params.model == 'hexapod'
    started = time.perf_counter()
    k = 0
    for i in range(steps):
        plant.reference = references[i:i + 1]
        plant.step()
        if (i + 1) % RECORD_EVERY_STEPS == 0 and k < records:
            out_t[k] = plant.time_s
            out_ref[k] = signal[i]
            if exact:  # the refresh has just put the pose of these joints there
                out_platform[k] = plant.mechanics.platform.translation[0]  # type: ignore[attr-defined]
            else:
                out_platform[k] = plant.platform_poses()[0, :3, 3]
            out_joints[k] = plant.joints[0]
            out_ext[k] = plant.extension_angle_rad[0]
            k += 1
    wall = time.perf_counter() - started
    return ChirpRun(direction, chirp, out_t, out_ref, out_platform, out_joints, out_ext,
                    chirp.duration_s / wall)


def local_derivatives(signal: np.ndarray, sample_s: float, window_s: float = FIT_WINDOW_S
                      ) -> tuple[np.ndarray, np.ndarray]:
    """(speed, acceleration) of each column by local linear / quadratic fits over window_s."""
    window = int(round(window_s / sample_s)) | 1  # odd number of samples
    speed = savgol_filter(signal, window, 1, deriv=1, delta=sample_s, axis=0, mode='interp')
    accel = savgol_filter(signal, window, 2, deriv=2, delta=sample_s, axis=0, mode='interp')
    return speed, accel


def bode(run: ChirpRun, output: np.ndarray, frequencies_hz: np.ndarray,
         periods: float = 2.0, min_window_s: float = 4.0, centre_s: float | None = None
         ) -> tuple[np.ndarray, np.ndarray]:
    """Gain (dB) and phase (deg) of ``output`` against the chirp at each frequency.

    The window is centred where the chirp passes the frequency, or at ``centre_s`` (for a
    constant-frequency sine).
    """
    chirp = run.chirp
    theta = chirp.phase(run.t_s)
    mags, phases = [], []
    for f in frequencies_hz:
        centre = chirp.time_of(float(f)) if centre_s is None else centre_s
        half = 0.5 * max(periods / float(f), min_window_s)
        mask = (run.t_s >= centre - half) & (run.t_s <= centre + half)
        t = run.t_s[mask]
        basis = np.column_stack([np.sin(theta[mask]), np.cos(theta[mask]), np.ones(t.size), t - centre])
        (a, b, _, _), *_ = np.linalg.lstsq(basis, output[mask], rcond=None)
        response = complex(a, b) / chirp.amplitude_m
        mags.append(20.0 * math.log10(max(abs(response), 1e-12)))
        phases.append(math.degrees(math.atan2(response.imag, response.real)))
    return np.array(mags), np.array(phases)


def default_frequencies(chirp: Chirp, count: int = 60) -> np.ndarray:
    """Analysis frequencies: log-spaced between 0.02 Hz (or f0) and 0.95·f1."""
    low = max(chirp.f0_hz, 0.02)
    return np.geomspace(low, 0.95 * chirp.f1_hz, count)


def analyse(run: ChirpRun, frequencies_hz: np.ndarray | None = None) -> dict[str, Any]:
    """The JSON report of ``couch_chirp``: speeds, accelerations, Bode, real-time factor."""
    sample_s = float(run.t_s[1] - run.t_s[0])
    f = default_frequencies(run.chirp) if frequencies_hz is None else frequencies_hz
    joint_speed, joint_accel = local_derivatives(run.joints_m, sample_s)
    axes = _axes(run.direction)
    platform_speed, platform_accel = local_derivatives(run.platform_m[:, axes], sample_s)
    # Edges of the record, where the fit window is cut, are left out.
    edge = int(round(FIT_WINDOW_S / sample_s))
    inner = slice(edge, len(run.t_s) - edge)
    commanded = run.platform_m[:, 2 if run.direction != 'longitudinal' else 1]
    mag, phase = bode(run, commanded, f)
    lat_mag, lat_phase = bode(run, run.platform_m[:, 0], f)
    return {
        'direction': run.direction,
        'chirp': {'amplitude_mm': run.chirp.amplitude_m * 1e3, 'f0_hz': run.chirp.f0_hz,
                  'f1_hz': run.chirp.f1_hz, 'duration_s': run.chirp.duration_s},
        'base_leg': {
            'max_speed_mm_s': float(np.abs(joint_speed[inner]).max() * 1e3),
            'max_accel_mm_s2': float(np.abs(joint_accel[inner]).max() * 1e3),
        },
        'platform': {
            'max_speed_mm_s': float(np.abs(platform_speed[inner]).max() * 1e3),
            'max_accel_mm_s2': float(np.abs(platform_accel[inner]).max() * 1e3),
        },
        'bode': {'f_hz': f.tolist(), 'mag_db': mag.tolist(), 'phase_deg': phase.tolist()},
        'lateral_bode': {'f_hz': f.tolist(), 'mag_db': lat_mag.tolist(),
                         'phase_deg': lat_phase.tolist()},
        'max_extension_angle_mrad': float(np.abs(run.extension_rad).max() * 1e3),
        'real_time_factor': run.real_time_factor,
    }


def plot(report: dict[str, Any], path: str) -> None:
    """Bode plots of a report (commanded direction and lateral motion) to a PNG."""
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    fig, (ax_mag, ax_phase) = plt.subplots(2, 1, sharex=True, figsize=(7, 6))
    for key, label in (('bode', f'{report["direction"]} (commanded)'), ('lateral_bode', 'lateral')):
        data = report[key]
        ax_mag.semilogx(data['f_hz'], data['mag_db'], label=label)
        ax_phase.semilogx(data['f_hz'], data['phase_deg'], label=label)
    ax_mag.set_ylabel('magnitude (dB)')
    ax_mag.axhline(0.0, color='grey', linewidth=0.5)
    ax_mag.legend()
    ax_phase.set_ylabel('phase (deg)')
    ax_phase.set_xlabel('frequency (Hz)')
    ax_mag.set_title(f'chirp, {report["direction"]}: simulated couch')
    for ax in (ax_mag, ax_phase):
        ax.grid(True, which='both', linewidth=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
