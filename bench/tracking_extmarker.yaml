# The default (adaptive, response inverse), the earlier default (pattern) and the same loop
# without prediction (what prediction must never be worse than, by more than 1 point) on
# the 18 external-marker traces of data/traces/extmarker/ (volunteers' chest and abdomen
# markers, 60 Hz), tracked in three directions, with the oracle and the ideal couch as
# references:
#   .venv/bin/couch_study bench/tracking_extmarker.yaml --out out/tracking_extmarker
traces:
  - {path: ../data/traces/extmarker, format: extmarker}
references: [oracle, ideal]
defaults:
  directions: [lateral, longitudinal, vertical]
settings:
  adaptive_3d:
    grid: {latency_s: [0, 0.2]}
  pattern_3d:
    predictor: pattern
    compensate: false
    grid: {latency_s: [0, 0.2]}
  hold_3d:
    predict: false
    grid: {latency_s: [0, 0.2]}
