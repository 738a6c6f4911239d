# The published figures of the CIVCO Protura that the simulated hexapod is fitted to and
# checked against: Jöhl A, Lang S, Ehrbar S, Guckenberger M, Klöck S, Meboldt M, Schmid
# Daners M. Modeling and performance evaluation of a robotic treatment couch for tumor
# tracking. Biomed Tech 2016; 61(5). DOI 10.1515/bmt-2015-0187 (the project's seed 002).
#
# How they were read: from the paper's text and Table 1, which state these numbers; the
# images of Fig. 7-10 are not in the text the project holds, so no point was read off a
# curve. Every value below is quoted with the sentence it comes from (section "Results,
# Input-output behavior with estimated parameters"). "Measurement" is the Protura; the
# paper's own model is listed separately where the text gives it.
#
# Chirp: 10 mm, 0.01 -> 1 Hz linear in 200 s; "longitudinal" = x chirp (output: the
# longitudinal platform position), "vertical" = z chirp (output: vertical), "both" = xz
# chirp (output: vertical; Fig. 9), "lateral" = xz chirp, vertical reference in, lateral
# platform position out (Fig. 10). Units: mm/s, mm/s^2, deg, dB, Hz.
table_1:  # mean, sd of the maxima (local linear / quadratic fits over 0.5 s)
  platform_speed_mm_s: {longitudinal: [20.21, 1.13], vertical: [18.62, 1.09], both: [14.77, 0.37]}
  platform_accel_mm_s2: {longitudinal: [55.18, 3.78], vertical: [68.94, 5.53], both: [45.06, 5.16]}
  base_leg_speed_mm_s: {longitudinal: [20.09, 1.28], vertical: [19.37, 1.29], both: [18.79, 0.29]}
  base_leg_accel_mm_s2: {longitudinal: [56.18, 4.78], vertical: [72.93, 6.16], both: [55.80, 4.13]}
phase_deg:  # [frequency Hz, phase deg]
  longitudinal:  # "the phase decreased from -4.31° at 0.10 Hz to -22.41° at 0.35 Hz (Figure 7)"
    - [0.10, -4.31]
    - [0.35, -22.41]
  vertical:  # "the phase showed a decrease from -6.65° at 0.10 Hz to -13.70° at 0.33 Hz"
    - [0.10, -6.65]
    - [0.33, -13.70]
  both:  # "The phase also showed a decrease from -7.05° at 0.10 Hz to -21.64° at 0.21 Hz"
    - [0.10, -7.05]
    - [0.21, -21.64]
magnitude_db:  # [frequency Hz, magnitude dB]
  longitudinal:
    # "able to follow the amplitude of the input signal in the longitudinal direction up to
    # 0.40 Hz": read as 0 dB (within the ±1 dB of the targets) from 0.10 to 0.40 Hz
    - [0.10, 0.0]
    - [0.20, 0.0]
    - [0.30, 0.0]
    # "The magnitude of the measurement peaks at 0.37 Hz reaching 1.22 dB"
    - [0.37, 1.22]
  vertical:
    # "managed to follow the magnitude of signals in the vertical direction with up to
    # 0.38 Hz": 0 dB from 0.10 to 0.38 Hz
    - [0.10, 0.0]
    - [0.20, 0.0]
    - [0.30, 0.0]
    - [0.38, 0.0]
  both:
    # "The magnitude was zero up to 0.23 Hz and decreased as the frequency increased"
    - [0.10, 0.0]
    - [0.23, 0.0]
lateral_peak:  # "a peak magnitude of about -9.25 dB at a frequency of 0.36 Hz"
  measurement: {f_hz: 0.36, mag_db: -9.25}
  paper_model: {f_hz: 0.32, mag_db: -13.41}  # "The magnitude of the model peaked at -13.41 dB at 0.32 Hz"
