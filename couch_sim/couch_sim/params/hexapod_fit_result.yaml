fitted:
  command_delay_s: 1.0000000013815513e-06
  kp: 56703.25131068846
  ki: 427.022903976365
  kd: 6479.894030052873
  viscous_friction_side_n_s_m: 6050.7563800911175
  viscous_friction_end_n_s_m: 6472.957049533287
  coulomb_friction_n: 0.36994742711030665
cost: 14.667177609225464
metrics:
  longitudinal:
    phase_deg: -3.815305204473933
    mag_db_0_3_hz: -0.47908559279802754
    max_speed_mm_s: 19.049698227381704
    max_accel_mm_s2: 68.2593172705775
  vertical:
    phase_deg: -6.683146601743746
    mag_db_0_3_hz: -1.022096058680269
    max_speed_mm_s: 19.066790258875127
    max_accel_mm_s2: 69.45997746654996
  both:
    phase_deg: -6.469881322031816
    mag_db_0_3_hz: -0.9425780433619053
    max_speed_mm_s: 18.524138096537357
    max_accel_mm_s2: 65.690735873621
  step:
    overshoot_mm: 0.022467412352346686
