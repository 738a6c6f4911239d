# How the adaptive loop's two tuned hyper-parameters were chosen: the lead ahead of the lag
# left after the response inverse (lead_fraction) and the experts' error memory
# (predictor_options.memory_s), by leave-one-trace-out over the six KIM liver traces (chosen
# on five, scored on the sixth), one choice for both latencies. The loop without prediction
# is there to check that prediction is never worse than it.
#   .venv/bin/couch_study bench/tracking_cv.yaml --out out/tracking_cv   (about 15 min here)
traces:
  - {path: ../data/traces/kim, format: kim, glob: 'LiverTraj_*.txt'}
references: [oracle, ideal]
defaults:
  directions: [lateral, longitudinal, vertical]
settings:
  adaptive:
    grid: {latency_s: [0, 0.2], lead_fraction: [0.5, 1.0, 1.5], predictor_options.memory_s: [5, 20]}
  hold:
    predict: false
    grid: {latency_s: [0, 0.2]}
cross_validation:
  adaptive: {tune: [lead_fraction, predictor_options.memory_s], per_latency: false}
