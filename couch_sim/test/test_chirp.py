"""Chirp analysis: the paper's local fits and the Bode estimate, on signals with known answers."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from couch_sim.plant.chirp import Chirp, ChirpRun, bode, local_derivatives
from couch_sim.plant.chirp_cli import main as chirp_main


def _run_of(chirp: Chirp, output: np.ndarray, t: np.ndarray) -> ChirpRun:
    platform = np.zeros((len(t), 3))
    platform[:, 2] = output
    return ChirpRun('vertical', chirp, t, chirp.amplitude_m * np.sin(chirp.phase(t)), platform,
                    np.zeros((len(t), 6)), np.zeros(len(t)), 1.0)


def test_local_fits_recover_speed_and_acceleration() -> None:
    t = np.arange(0, 10, 0.004)
    signal = (0.5 * 0.07 * t**2 + 0.01 * t)[:, None]
    speed, accel = local_derivatives(signal, 0.004)
    np.testing.assert_allclose(speed[200:-200, 0], 0.07 * t[200:-200] + 0.01, rtol=1e-9)
    np.testing.assert_allclose(accel[200:-200, 0], 0.07, rtol=1e-9)


def test_bode_of_a_known_delay_and_gain() -> None:
    chirp = Chirp(amplitude_m=0.01, f0_hz=0.01, f1_hz=1.0, duration_s=200.0)
    t = np.arange(0.004, 200.0, 0.004)
    delay_s, gain = 0.12, 0.8
    output = gain * chirp.amplitude_m * np.sin(chirp.phase(t - delay_s))
    f = np.array([0.1, 0.3, 0.6])
    mag, phase = bode(_run_of(chirp, output, t), output, f)
    np.testing.assert_allclose(mag, 20 * math.log10(gain), atol=0.05)
    np.testing.assert_allclose(phase, -360.0 * f * delay_s, atol=0.6)


def test_chirp_cli_refuses_bad_arguments(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / 'x.json'
    assert chirp_main(['--direction', 'vertical', '--f0-hz', '2', '--f1-hz', '1', '--json', str(out)]) == 2
    assert 'expected 0 < amplitude' in capsys.readouterr().err
    assert chirp_main(['--direction', 'vertical', '--params', str(tmp_path / 'none.yaml'),
                       '--json', str(out)]) == 2
    assert 'cannot read plant parameters' in capsys.readouterr().err
    assert not out.exists()


def test_short_chirp_report(tmp_path: Path) -> None:
    out, png = tmp_path / 'r.json', tmp_path / 'r.png'
    assert chirp_main(['--direction', 'both', '--duration-s', '20', '--f0-hz', '0.2',
                       '--f1-hz', '0.5', '--json', str(out), '--plot', str(png)]) == 0
    report = json.loads(out.read_text())
    assert set(report) >= {'direction', 'base_leg', 'platform', 'bode', 'lateral_bode',
                           'real_time_factor'}
    assert report['base_leg']['max_speed_mm_s'] <= 20.09 * 1.2
    assert len(report['bode']['f_hz']) == len(report['bode']['mag_db'])
    assert png.stat().st_size > 10_000
