# The default (adaptive, response inverse) and the earlier default (pattern) on the 18 external-marker traces of data/traces/extmarker/
# (volunteers' chest and abdomen markers, 60 Hz), tracked in three directions, with the
# oracle and the ideal couch as references:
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
