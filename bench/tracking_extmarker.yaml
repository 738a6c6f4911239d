# The pattern predictor on the 18 external-marker traces of data/traces/extmarker/
# (volunteers' chest and abdomen markers, 60 Hz), tracked in three directions, with the
# oracle and the ideal couch as references:
#   .venv/bin/couch_study bench/tracking_extmarker.yaml --out out/tracking_extmarker
traces:
  - {path: ../data/traces/extmarker, format: extmarker}
references: [oracle, ideal]
defaults:
  directions: [lateral, longitudinal, vertical]
settings:
  pattern_3d:
    predictor: pattern
    grid: {latency_s: [0, 0.2]}
