# Simulated tilt-and-roll table (Litzenberg et al.). The paper gives no dynamics: speeds,
# accelerations, masses and gains are assumed plausible values for a standard couch.
model: tilt_roll
step_s: 0.001
command_delay_s: 0.02
trajectory:
  # speed and acceleration limits: the model's joint_limits (couch_kinematics/geometry/tilt_roll.yaml)
  synchronize: true  # joints of one couch keep their proportions when limited
pid:
  kp: [1.0e6, 1.0e6, 1.0e6, 8.0e5, 3.0e5, 3.0e5]
  ki: [5.0e5, 5.0e5, 5.0e5, 4.0e5, 1.5e5, 1.5e5]
  kd: [5.0e4, 5.0e4, 5.0e4, 4.0e4, 1.5e4, 1.5e4]
  kv: [1000.0, 1000.0, 1000.0, 1000.0, 500.0, 500.0]   # velocity feedforward = viscous friction
  ka: [400.0, 400.0, 400.0, 300.0, 100.0, 100.0]   # acceleration feedforward = joint mass
  integrate_while_moving: false   # integrators correct at rest; the feedforward carries the motion
  derivative_filter_s: 0.01
  force_limit_n: [1.0e4, 1.0e4, 2.0e4, 1.0e4, 5.0e3, 5.0e3]
mechanics:
  mass: [400.0, 400.0, 400.0, 300.0, 100.0, 100.0]
  static_load: [0.0, 0.0, 3924.0, 0.0, 981.0, 981.0]
  viscous_friction: [1000.0, 1000.0, 1000.0, 1000.0, 500.0, 500.0]
  coulomb_friction: [50.0, 50.0, 50.0, 50.0, 25.0, 25.0]
  coulomb_velocity: 0.002
