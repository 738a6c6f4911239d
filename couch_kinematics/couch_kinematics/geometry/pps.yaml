# Serial patient positioner after Flanz et al., NPTC / MGH (seed 001).
# Strokes and ranges are the paper's Table 1; home is the middle of each stroke. The
# positions of the axes are not in the paper: these are the couch developers' layout, with
# the column base 2.5 m from the treatment point (the lever arm of the paper's accuracy
# example) and the rotary axis through the isocentre at the zero position.
#
# Points in m, iec_fixed axes (+X right facing the gantry, +Y toward the gantry, +Z up),
# all joints at zero (the treatment point at the isocentre).

# Base plate of the lateral carriage, under the floor.
column_base_m: [0.0, -2.5, -1.2]
# A point on the rotary (turntable) axis, which is vertical.
rotary_axis_m: [0.0, 0.0, -0.6]
# A point on the pitch axis (parallel to X at zero) and on the roll axis (parallel to Y).
pitch_axis_m: [0.0, 0.0, -0.25]
roll_axis_m: [0.0, 0.0, -0.2]

limits:
  lateral_m: [-1.128, 1.128]          # stroke 225.6 cm
  longitudinal_m: [-0.7365, 0.7365]   # stroke 147.3 cm
  vertical_m: [-0.28, 0.28]           # stroke 56 cm
  rotation_treatment_deg: [-90.0, 90.0]
  rotation_handling_deg: [-180.0, 180.0]
  pitch_deg: [-3.0, 3.0]
  roll_deg: [-3.0, 3.0]

# Motion limits of each joint, named as in ros2_control's joint_limits, SI (m/s and m/s^2,
# rad/s and rad/s^2 for the rotations). The paper gives no dynamics: these are assumed
# plausible values for a large positioner. The planner and the couch's own trajectory
# generator (the simulated one too) use these.
joint_limits:
  lateral: {max_velocity: 0.05, max_acceleration: 0.1}
  longitudinal: {max_velocity: 0.05, max_acceleration: 0.1}
  vertical: {max_velocity: 0.03, max_acceleration: 0.06}
  rotation: {max_velocity: 0.05, max_acceleration: 0.1}
  pitch: {max_velocity: 0.01, max_acceleration: 0.02}
  roll: {max_velocity: 0.01, max_acceleration: 0.02}
