fitted:
  command_delay_s: 0.0
  kp: 47478.4
  ki: 427.0
  kd: 6473.7
  viscous_friction_side_n_s_m: 6202.6
  viscous_friction_end_n_s_m: 9942.4
  coulomb_friction_n: 0.37
  velocity_feedforward_side_n_s_m: 500.0
cost: 36.137966808411406
metrics:
  longitudinal:
    phase_deg: -4.281331063869777
    mag_db_0_3_hz: -0.6370004422516276
    max_speed_mm_s: 18.870629582759705
    max_accel_mm_s2: 65.44211594276373
  vertical:
    phase_deg: -6.545180275531322
    mag_db_0_3_hz: -0.9326074258589814
    max_speed_mm_s: 17.46488845567286
    max_accel_mm_s2: 62.2704573032131
  both:
    phase_deg: -6.246029148866882
    mag_db_0_3_hz: -0.8413765303749127
    max_speed_mm_s: 18.556145856162555
    max_accel_mm_s2: 64.48910642611943
  step:
    overshoot_mm: 0.03788262235340269
