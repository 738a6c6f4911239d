# Tilt-and-roll table after Litzenberg et al., Med. Phys. 1999 (seed 000).
# The paper gives no dimensions: these are a plausible layout of its description (a
# universal joint under the centre of the table, two linear actuators supporting the foot
# end), chosen by the couch developers. Replace them with your table's measured values.
#
# Coordinates in m, axes of iec_fixed (+X right facing the gantry, +Y toward the gantry,
# +Z up), table level, turntable at zero.

# Position of the universal joint (centre of the couch reference system) in iec_fixed:
# 0.4 m from the isocentre toward the foot end, 0.35 m below it.
universal_joint_m: [0.0, -0.4, -0.35]

# Actuator mounts relative to the universal joint (a_nt top, a_nb bottom), table level.
# Two vertical actuators 0.6 m toward the foot end, 0.4 m apart laterally, 0.4 m long.
top_mounts_m:
  - [-0.2, -0.6, 0.0]
  - [0.2, -0.6, 0.0]
bottom_mounts_m:
  - [-0.2, -0.6, -0.4]
  - [0.2, -0.6, -0.4]

limits:
  pedestal_x_m: [-0.25, 0.25]
  pedestal_y_m: [-0.5, 0.5]
  pedestal_z_m: [-0.3, 0.3]
  turntable_deg: [-95.0, 95.0]
  # "the correctional rotations are small (< 5 degrees)"
  tilt_deg: [-5.0, 5.0]
  roll_deg: [-5.0, 5.0]
  # length change from the level table; +-5 degrees of tilt and roll together need < 0.072 m
  actuator_m: [-0.075, 0.075]

# Motion limits of each joint, named as in ros2_control's joint_limits, SI (m/s and m/s^2,
# rad/s and rad/s^2 for the turntable). The paper gives no dynamics: these are assumed
# plausible values for a standard couch. The planner and the couch's own trajectory
# generator (the simulated one too) use these.
joint_limits:
  pedestal_x: {max_velocity: 0.03, max_acceleration: 0.06}
  pedestal_y: {max_velocity: 0.05, max_acceleration: 0.1}
  pedestal_z: {max_velocity: 0.02, max_acceleration: 0.04}
  turntable: {max_velocity: 0.05, max_acceleration: 0.1}
  actuator: {max_velocity: 0.005, max_acceleration: 0.01}   # both actuators
