"""couch_correct: setpoints, the forward check, JSON, and exit status 2 for bad input."""

from __future__ import annotations

import json
import re

import pytest

from couch_kinematics.cli import main


@pytest.mark.parametrize('model', ['tilt_roll', 'hexapod', 'pps'])
def test_json_output(model: str, capsys: pytest.CaptureFixture[str]) -> None:
    code = main(['--model', model, '--translation-mm', '2', '-1', '0.5',
                 '--rotation-deg', '1', '0.5', '-0.3', '--json'])
    assert code == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) == {'model', 'setpoints', 'residual', 'geometry'}
    assert out['model'] == model
    assert len(out['setpoints']) == 6
    assert out['residual']['translation_m'] < 1e-9
    assert out['residual']['rotation_rad'] < 1e-9
    assert 'limits' in out['geometry']


def test_text_output_names_joints_and_units(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(['--model', 'pps', '--translation-mm', '0', '0', '10',
                 '--rotation-deg', '0', '0', '0']) == 0
    out = capsys.readouterr().out
    assert 'vertical       +0.010000000 m' in out
    assert 'forward check: residual' in out


@pytest.mark.parametrize(
    ('args', 'pattern'),
    [
        (['--model', 'tilt_roll', '--translation-mm', '0', '0', '0', '--rotation-deg', '0', '6', '0'],
         'tilt = 0.10471975'),
        (['--model', 'hexapod', '--translation-mm', '0', '300', '0', '--rotation-deg', '0', '0', '0'],
         'base_leg_'),
        (['--model', 'pps', '--translation-mm', 'nan', '0', '0', '--rotation-deg', '0', '0', '0'],
         r'translation\[0\] is nan'),
        (['--model', 'pps', '--translation-mm', '0', '0', '0', '--rotation-deg', '0', '0', '0',
          '--geometry', '/no/such/file.yaml'], 'cannot read geometry file'),
    ],
)
def test_invalid_corrections_exit_2_with_one_line(
    args: list[str], pattern: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(args) == 2
    captured = capsys.readouterr()
    assert captured.out == ''
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith('couch_correct: ')
    assert re.search(pattern, lines[0])
