# Simulated Protura-type hexapod: internal controller and mechanics (Jöhl et al. 2016).
# Units SI. "paper": a value the paper states; "fit": identified by couch_fit_plant against
# the paper's published figures (every figure of params/paper_figures.yaml, issue 33); "assumed": a
# plausible value the paper does not give and the fit does not depend on much.
model: hexapod
step_s: 0.001                      # fixed step of the plant
command_delay_s: 0.001  # fit (couch_fit_plant): s
refresh_steps: 4                   # kinematics and mass matrix refreshed every 4 ms

trajectory:
  # speed and acceleration limits: the model's joint_limits (couch_kinematics/geometry/hexapod.yaml)
  synchronize: true                # joints of one couch keep their proportions when limited

pid:
  kp: 38690.4  # fit (couch_fit_plant): N/m
  ki: 1.02636  # fit: N/(m s)
  kd: 3073.86  # fit: N s/m
  derivative_filter_s: 0.01        # assumed
  force_limit_n: 3000.0            # assumed: motor force limit per base-leg joint
  kv: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]  # N s/m, velocity feedforward of the trajectory
                                   # generator's speed: none, as in the paper

mechanics:
  platform_mass_kg: 120.0          # assumed: platform and extension, no patient (as measured)
  platform_cg_m: [0.0, -0.2, -0.3] # assumed: table-top coordinates (iec_fixed at home)
  platform_inertia_kg_m2:          # assumed: about the CG, table-top axes
    - [12.0, 0.0, 0.0]
    - [0.0, 4.0, 0.0]
    - [0.0, 0.0, 15.0]
  patient_mass_kg: 0.0             # the paper found the patient's weight of little influence
  patient_cg_m: [0.0, 0.2, -0.1]
  slider_mass_kg: 6.0              # assumed
  viscous_friction_n_s_m: [1647.88, 3774.97, 6998.56, 3390.47, 6998.56, 3774.97]  # fit: legs 1-6
  coulomb_friction_n: [0.176087, 6.59402, 0.209098, 0.176087, 0.209098, 6.59402]  # fit: legs 1-6
  coulomb_velocity_m_s: 0.001      # assumed: tanh smoothing of the Coulomb friction (issue 33: 1 mm/s, sharp enough to separate the lags, smooth enough to settle)
  # Leg drives: 0 stiffness is a rigid drive (the force acts on the slider). Otherwise the
  # drive force moves a motor of motor_mass_kg, which pushes the slider through a dead band
  # of full width drive_play_m and a spring-damper beyond it. The couch's weight preloads
  # every drive (doc/plant.md): no play opens in the paper's chirps.
  drive_stiffness_n_m: 0.0         # assumed: rigid drives, legs 1-6
  drive_damping_n_s_m: 4000.0      # assumed: used with a stiffness only
  drive_play_m: 0.0                # fit: no effect (the weight preloads every drive), legs 1-6
  motor_mass_kg: 10.0              # assumed: reflected motor and spindle inertia
  gravity_m_s2: 9.81

extension:
  joint_m: [0.0, 0.05, -0.3]       # assumed: hinge at the platform's front end
  mass_kg: 15.0                    # assumed
  cg_distance_m: 0.5               # assumed: toward the gantry
  inertia_kg_m2: 5.0               # assumed: about the hinge
  stiffness_n_m_rad: 800.0         # assumed: about 2 mrad of tilt under a 0.07 m/s^2 step
  residual_stiffness_n_m_rad: 20.0 # assumed: inside the play
  damping_n_m_s_rad: 40.0          # assumed
  play_rad: 0.0005                 # assumed
