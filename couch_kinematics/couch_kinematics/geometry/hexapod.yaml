# Protura-type hexapod after Jöhl et al., Biomed. Tech. 2016 (seed 002).
# The paper gives no dimensions. This layout was designed by the couch developers
# (python -m couch_kinematics.hexapod_design prints it and its checks) to reproduce the
# paper's Table 1 ratios of base-leg speed to platform speed:
#   longitudinal chirp 1.00 (paper 20.09/20.21 = 0.99), vertical 1.02 (19.37/18.62 = 1.04),
#   both 1.30 (18.79/14.77 = 1.27),
# and to stay clear of singularities over +-50 mm and +-3 degrees about the isocentre
# (condition number of du/dx at most 21.8, legs at least cos 0.52 from their slides,
# sliders within 0.215 m of home).
#
# Coordinates in m, iec_fixed axes (+X right facing the gantry, +Y toward the gantry,
# +Z up), table top at the zero pose. Jöhl's x (longitudinal) is +Y, his y (lateral) -X.
# Legs 1 and 4 at the short ends slide laterally; legs 2, 3, 5, 6 slide longitudinally.
platform_joints_m:
- [0.0, 0.0, -0.37]
- [0.3, -0.01, -0.37]
- [0.3, -0.63, -0.37]
- [0.0, -0.64, -0.37]
- [-0.3, -0.63, -0.37]
- [-0.3, -0.01, -0.37]
base_joints_m:
- [-0.412371, 0.0, -0.77]
- [0.32, 0.814561, -0.605]
- [0.32, -1.454561, -0.605]
- [-0.412371, -0.64, -0.77]
- [-0.32, -1.454561, -0.605]
- [-0.32, 0.814561, -0.605]
slide_directions:
- [1.0, 0.0, 0.0]
- [0.0, 1.0, 0.0]
- [0.0, 1.0, 0.0]
- [1.0, 0.0, 0.0]
- [0.0, -1.0, 0.0]
- [0.0, -1.0, 0.0]
# Legs closer than this cosine to perpendicular to their slide count as singular.
min_leg_slide_cosine: 0.1
limits:
  base_leg_m: [-0.25, 0.25]
# Motion limits of each joint, named as in ros2_control's joint_limits, SI (m/s, m/s^2).
# The planner and the couch's own trajectory generator (the simulated one too) use these.
joint_limits:
  base_leg:                  # all six base-leg joints
    max_velocity: 0.02009    # Jöhl et al. 2016: base-leg speed limit, 20.09 mm/s
    max_acceleration: 0.07293  # Jöhl et al. 2016: base-leg acceleration limit, 72.93 mm/s^2
