# The README's tracking table (doc/tracking.md): eight settings on the six KIM liver traces,
# with the oracle and the ideal couch as references. bench/bench_tracking.py runs it;
# by hand: .venv/bin/couch_study bench/tracking.yaml --out out/tracking
traces:
  - {path: ../data/traces/kim, format: kim, glob: 'LiverTraj_*.txt'}
references: [oracle, ideal]
settings:
  # The setting of Jöhl et al. 2016: their two directions, no prediction, the position
  # known at once (sampled at the control rate, no latency).
  paper_known_at_once: {predict: false, directions: [longitudinal, vertical], imaging_rate_hz: 100}
  # What a node sees from a 5 Hz imager: the samples held.
  paper_hold_5hz: {predict: false, directions: [longitudinal, vertical]}
  # The controller's defaults: the adaptive predictor and the response inverse.
  adaptive_3d_latency_0: {directions: [lateral, longitudinal, vertical]}
  adaptive_3d_latency_0.2: {directions: [lateral, longitudinal, vertical], latency_s: 0.2}
  # The default before issue 16: pattern matching, forecasting over the couch's lag too.
  pattern_3d_latency_0: {predictor: pattern, compensate: false, directions: [lateral, longitudinal, vertical]}
  pattern_3d_latency_0.2: {predictor: pattern, compensate: false, directions: [lateral, longitudinal, vertical], latency_s: 0.2}
  # The same loop without prediction: what prediction must never be worse than.
  hold_3d_latency_0: {predict: false, directions: [lateral, longitudinal, vertical]}
  hold_3d_latency_0.2: {predict: false, directions: [lateral, longitudinal, vertical], latency_s: 0.2}
targets:
  adaptive_3d_latency_0: 0.85
  adaptive_3d_latency_0.2: 0.80
