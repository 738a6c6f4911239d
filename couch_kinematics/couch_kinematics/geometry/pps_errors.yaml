# Engineering error budget of the serial PPS, after the six kinds of source listed by
# Flanz et al. (rail curvature, assembly/mounting, deflection, actuator measurement,
# machining, backlash and clearances). The paper gives the kinds, not the values: these
# magnitudes are the couch developers' plausible choices for a large cantilevered
# positioner, so that the sums come out of the order of the paper's Table 3.
#
# Each source adds to one generalized error (dx dy dz in m, ex ey ez in rad, in frame F_i
# at the origin of joint i) the polynomial c0 + c1*q + c2*q^2 of that frame's joint q
# (m or rad). For a random source the value is its standard deviation.

# Accuracy of the measurements used for calibration (laser tracker): repeatable errors
# smaller than this cannot be measured, hence not corrected.
measurement_accuracy_m: 1.0e-4
measurement_accuracy_rad: 3.0e-5

sources:
  # frame 1: lateral carriage on its rails (the base plate)
  - {name: base plate mounting angle about X, frame: 1, component: ex, coefficients: [8.0e-4]}
  - {name: base plate mounting angle about Y, frame: 1, component: ey, coefficients: [-5.0e-4]}
  - {name: base plate mounting angle about Z, frame: 1, component: ez, coefficients: [3.0e-4]}
  - {name: lateral rail curvature (vertical), frame: 1, component: dz, coefficients: [0.0, 0.0, 6.0e-4]}
  - {name: lateral rail curvature (horizontal), frame: 1, component: dy, coefficients: [0.0, 0.0, 3.0e-4]}
  - {name: lateral carriage pitch along the rail, frame: 1, component: ex, coefficients: [0.0, 2.0e-4]}
  - {name: lateral screw pitch error, frame: 1, component: dx, coefficients: [0.0, 2.0e-4]}
  # frame 2: longitudinal axis
  - {name: longitudinal axis mounting angle about X, frame: 2, component: ex, coefficients: [3.0e-4]}
  - {name: longitudinal axis mounting angle about Z, frame: 2, component: ez, coefficients: [-4.0e-4]}
  - {name: longitudinal rail curvature (vertical), frame: 2, component: dz, coefficients: [0.0, 0.0, 8.0e-4]}
  - {name: longitudinal carriage pitch (deflection under the cantilever), frame: 2, component: ex, coefficients: [0.0, 3.0e-4]}
  - {name: longitudinal screw pitch error, frame: 2, component: dy, coefficients: [0.0, 2.0e-4]}
  # frame 3: vertical column
  - {name: column tilt about X, frame: 3, component: ex, coefficients: [-6.0e-4]}
  - {name: column tilt about Y, frame: 3, component: ey, coefficients: [3.0e-4]}
  - {name: vertical screw pitch error, frame: 3, component: dz, coefficients: [0.0, 3.0e-4]}
  # frame 4: rotary axis (turntable)
  - {name: rotary axis tilt about X, frame: 4, component: ex, coefficients: [1.0e-4]}
  - {name: rotary axis tilt about Y, frame: 4, component: ey, coefficients: [1.0e-4]}
  - {name: rotary encoder offset, frame: 4, component: ez, coefficients: [1.0e-4]}
  - {name: rotary bearing runout, frame: 4, component: dx, coefficients: [3.0e-5, 0.0, 2.0e-5]}
  # frames 5 and 6: pitch and roll
  - {name: pitch encoder offset, frame: 5, component: ex, coefficients: [1.0e-4]}
  - {name: pitch axis machining (position), frame: 5, component: dz, coefficients: [5.0e-5]}
  - {name: roll encoder offset, frame: 6, component: ey, coefficients: [1.0e-4]}
  - {name: roll axis machining (position), frame: 6, component: dx, coefficients: [5.0e-5]}
  # random: backlash and clearances (standard deviations)
  - {name: lateral backlash, frame: 1, component: dx, coefficients: [2.0e-5], kind: random}
  - {name: longitudinal backlash, frame: 2, component: dy, coefficients: [2.0e-5], kind: random}
  - {name: vertical backlash, frame: 3, component: dz, coefficients: [2.0e-5], kind: random}
  - {name: lateral carriage clearance (angle about X), frame: 1, component: ex, coefficients: [2.0e-5], kind: random}
  - {name: longitudinal carriage clearance (angle about X), frame: 2, component: ex, coefficients: [2.0e-5], kind: random}
  - {name: rotary clearance, frame: 4, component: ez, coefficients: [4.0e-5], kind: random}
  - {name: pitch and roll clearance, frame: 5, component: ex, coefficients: [2.0e-5], kind: random}
