"""couch_fit_plant's parts that need no chirp: parameters in and out, figures, conditioning."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from couch_sim.plant.core import PlantParameters, default_parameters
from couch_sim.plant.fit import (
    DIRECTIONS,
    DOC_BEGIN,
    DOC_END,
    FITTED,
    PAPER,
    RESPONSE_LIMITS_S,
    STARTS,
    conditioning,
    figures,
    get_values,
    halt_to_rest_s,
    replace_section,
    report_markdown,
    residuals,
    settle_s,
    with_values,
    write_parameters,
)

VALUES = (0.012, 50000.0, 900.0, 5000.0, 15000.0, 11000.0, 4000.0, 4200.0, 12.0, 0.5, 3.0, 4e-4)


def test_values_round_trip() -> None:
    params = with_values(default_parameters(), VALUES)
    assert get_values(params) == pytest.approx(VALUES)
    viscous = params.mechanics['viscous_friction_n_s_m']
    assert viscous == [15000.0, 4000.0, 4200.0, 11000.0, 4200.0, 4000.0]  # legs 1-6
    # Play gives the end legs a drive; the side legs' stay rigid.
    assert params.mechanics['drive_play_m'] == [4e-4, 0.0, 0.0, 4e-4, 0.0, 0.0]
    assert params.mechanics['drive_stiffness_n_m'] == [2e6, 0.0, 0.0, 2e6, 0.0, 0.0]


def test_no_play_leaves_the_drives_rigid() -> None:
    packaged = default_parameters()
    values = get_values(packaged)
    assert values[-1] == 0.0
    mech = with_values(packaged, values).mechanics
    for key in ('drive_stiffness_n_m', 'drive_play_m'):
        assert mech[key] == packaged.mechanics[key] == 0.0


def test_starts_within_bounds() -> None:
    for start in STARTS:
        assert len(start) == len(FITTED)
        assert all(p.low <= v <= p.high for p, v in zip(FITTED, start))


def test_parameter_file_round_trip(tmp_path: Path) -> None:
    path = tmp_path / 'fitted.yaml'
    write_parameters(VALUES, str(path))
    loaded = PlantParameters.load(path)
    assert get_values(loaded) == pytest.approx(VALUES, rel=1e-5)
    assert '# Simulated Protura' in path.read_text()  # the packaged file's comments kept
    # Everything not fitted is the packaged file's.
    assert loaded.derivative_filter_s == default_parameters().derivative_filter_s


def test_parameter_file_needs_the_fitted_lines(tmp_path: Path) -> None:
    template = tmp_path / 'bare.yaml'
    template.write_text('model: hexapod\n')
    with pytest.raises(ValueError, match='no line "command_delay_s:"'):
        write_parameters(VALUES, str(tmp_path / 'out.yaml'), str(template))


def _evaluation(phase_deg: float, lateral_db: float) -> dict:
    f = np.linspace(0.02, 0.95, 200).tolist()
    flat = {'f_hz': f, 'mag_db': [0.0] * len(f), 'phase_deg': [phase_deg] * len(f)}
    lateral = {'f_hz': f, 'mag_db': [lateral_db] * len(f), 'phase_deg': [0.0] * len(f)}
    out: dict = {d: {'platform': {'max_speed_mm_s': 20.0, 'max_accel_mm_s2': 60.0},
                     'base_leg': {'max_speed_mm_s': 20.0, 'max_accel_mm_s2': 60.0},
                     'bode': flat, 'lateral_bode': lateral} for d in DIRECTIONS}
    out['step_overshoot_mm'] = 0.0
    out['response'] = {'settle_s': 2.0, 'halt_to_rest_s': 2.44}
    return out


def test_figures_in_sds() -> None:
    figs = figures(_evaluation(-4.31, -9.25))
    assert len(figs) == 12 + sum(len(PAPER[k][d]) for k in ('phase_deg', 'magnitude_db')
                                 for d in DIRECTIONS) + 1
    speed = figs[0]  # platform speed, longitudinal: 20.21 ± 1.13, the floor 1.3 mm/s counts
    assert speed.scale == 1.3
    assert speed.residual == pytest.approx((20.0 - 20.21) / 1.3)
    by_name = {f.name: f for f in figs}
    assert by_name['phase longitudinal 0.10 Hz'].residual == pytest.approx(0.0, abs=1e-9)
    assert by_name['lateral peak (xz)'].residual == pytest.approx(0.0, abs=1e-9)
    r = residuals(_evaluation(-4.31, -9.25))
    assert len(r) == len(figs) + 3
    # The response figures count only beyond the packaged plant's: the halt's 0.5 s over.
    assert r[-2:] == pytest.approx([0.0, 0.5 / 0.25])


def test_conditioning_names_what_the_data_do_not_pin_down() -> None:
    rng = np.random.default_rng(0)
    jac = rng.normal(size=(30, len(FITTED)))
    jac[:, 3] = 1e-6 * rng.normal(size=30)  # kd does not change any figure
    cond = conditioning(jac)
    assert cond['not_pinned_down'] == [FITTED[3].name]
    assert cond['condition_number'] > 1e4


def test_report_lists_every_figure() -> None:
    text = report_markdown(_evaluation(-5.0, -12.0), None, VALUES)
    assert text.count('\n| ') >= 30
    assert 'Table 1 means within 1 sd' in text


def test_doc_section_replaced(tmp_path: Path) -> None:
    doc = tmp_path / 'plant.md'
    doc.write_text(f'# Plant\n\nbefore\n{DOC_BEGIN}\nold table\n{DOC_END}\nafter\n')
    replace_section(str(doc), '## Reproduction\n\n| a |\n\n## Parameters\n')
    text = doc.read_text()
    assert 'old table' not in text
    assert f'{DOC_BEGIN}\n### Reproduction' in text and '\n### Parameters\n' in text
    assert text.endswith(f'{DOC_END}\nafter\n') and 'before' in text


def test_doc_section_needs_its_markers(tmp_path: Path) -> None:
    doc = tmp_path / 'plant.md'
    doc.write_text('# Plant\n')
    with pytest.raises(ValueError, match='expected <!-- reproduction:begin -->'):
        replace_section(str(doc), 'x')


def test_response_figures_of_the_packaged_plant() -> None:
    params = default_parameters()
    assert settle_s(params) == pytest.approx(RESPONSE_LIMITS_S['settle_s'], abs=0.01)
    assert halt_to_rest_s(params) == pytest.approx(RESPONSE_LIMITS_S['halt_to_rest_s'],
                                                   abs=0.01)
