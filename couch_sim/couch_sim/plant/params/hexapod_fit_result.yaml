# couch_fit_plant's short experiments at the packaged values (params/hexapod.yaml);
# the full 200 s chirps are in the README.
# As fitted, before issue 30's fix of the trajectory generator (it no longer jumps to a
# lowered synchronized speed limit within a step); with it the accelerations are
# longitudinal 61.51, vertical 54.55 (below Table 1's band) and both 61.96 mm/s².
fitted:
  command_delay_s: 0.005
  kp: 44000.0
  ki: 427.0
  kd: 6473.7
  viscous_friction_side_n_s_m: 6202.6
  viscous_friction_end_n_s_m: 9942.4
  coulomb_friction_n: 0.37
  velocity_feedforward_side_n_s_m: 0.0
cost: 72.67801667034496
metrics:
  longitudinal:
    phase_deg: -5.199218093285946
    mag_db_0_3_hz: -0.7746961467606401
    max_speed_mm_s: 18.5469534698493
    max_accel_mm_s2: 63.12317031131172
  vertical:
    phase_deg: -5.293532396146185
    mag_db_0_3_hz: -0.5366186616292224
    max_speed_mm_s: 17.091736747893254
    max_accel_mm_s2: 60.39125821697265
  both:
    phase_deg: -5.17676058539348
    mag_db_0_3_hz: -0.47072652222143097
    max_speed_mm_s: 18.511897117016733
    max_accel_mm_s2: 63.38053558146016
  step:
    overshoot_mm: 0.013257605126616376
