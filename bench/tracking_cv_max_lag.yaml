# How the largest residual lag estimate (max_lag_s, with the response inverse) was chosen:
# by leave-one-trace-out over all 24 shared traces (the six KIM liver traces and the 18
# external-marker ones; chosen on 23, scored on the one left out), one choice for both
# latencies. The loop without prediction is there to check that prediction is never worse.
#   .venv/bin/couch_study bench/tracking_cv_max_lag.yaml --out out/tracking_cv_max_lag
traces:
  - {path: ../data/traces/kim, format: kim, glob: 'LiverTraj_*.txt'}
  - {path: ../data/traces/extmarker, format: extmarker}
defaults:
  directions: [lateral, longitudinal, vertical]
settings:
  adaptive:
    grid: {latency_s: [0, 0.2], max_lag_s: [0.15, 0.6]}
  hold:
    predict: false
    grid: {latency_s: [0, 0.2]}
cross_validation:
  adaptive: {tune: [max_lag_s], per_latency: false}
