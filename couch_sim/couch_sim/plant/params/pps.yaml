# Simulated NPTC serial PPS (Flanz et al.). The paper gives no dynamics: speeds,
# accelerations, masses and gains are assumed plausible values for a large positioner.
model: pps
step_s: 0.001
command_delay_s: 0.02
trajectory:
  # speed and acceleration limits: the model's joint_limits (couch_kinematics/geometry/pps.yaml)
  synchronize: true  # joints of one couch keep their proportions when limited
pid:
  kp: [2.0e6, 2.0e6, 2.0e6, 2.0e6, 5.0e5, 5.0e5]
  ki: [1.0e6, 1.0e6, 1.0e6, 1.0e6, 2.5e5, 2.5e5]
  kd: [8.0e4, 7.0e4, 6.0e4, 5.0e4, 1.5e4, 1.5e4]
  kv: [2000.0, 2000.0, 2000.0, 2000.0, 1000.0, 1000.0]   # velocity feedforward = viscous friction
  ka: [900.0, 700.0, 500.0, 400.0, 150.0, 150.0]   # acceleration feedforward = joint mass
  integrate_while_moving: false   # integrators correct at rest; the feedforward carries the motion
  derivative_filter_s: 0.01
  force_limit_n: [2.0e4, 2.0e4, 3.0e4, 2.0e4, 1.0e4, 1.0e4]
mechanics:
  mass: [900.0, 700.0, 500.0, 400.0, 150.0, 150.0]    # kg, or kg m^2 for rotations
  static_load: [0.0, 0.0, 4905.0, 0.0, 0.0, 0.0]      # N or N m held at rest (500 kg on the column)
  viscous_friction: [2000.0, 2000.0, 2000.0, 2000.0, 1000.0, 1000.0]
  coulomb_friction: [100.0, 100.0, 100.0, 100.0, 50.0, 50.0]
  coulomb_velocity: 0.002
