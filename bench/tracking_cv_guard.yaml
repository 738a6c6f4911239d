# How the loop guard's two hyper-parameters were chosen: its memory (guard_memory_s) and
# how long it waits before it first acts (guard_warmup_s), by leave-one-trace-out over the
# 24 shared traces (the six KIM liver traces and the 18 external-marker ones): chosen on
# 23 among the choices never more than 1 point below holding (the same loop without
# prediction) on any of them at either latency, the best mean of the two latencies'
# medians; scored on the trace left out. The unguarded loop is there for comparison.
#   .venv/bin/couch_study bench/tracking_cv_guard.yaml --out out/tracking_cv_guard
#   (about 5 minutes here)
traces:
  - {path: ../data/traces/kim, format: kim, glob: 'LiverTraj_*.txt'}
  - {path: ../data/traces/extmarker, format: extmarker}
references: [oracle, ideal]
defaults:
  directions: [lateral, longitudinal, vertical]
settings:
  adaptive:
    grid: {latency_s: [0, 0.2], guard_memory_s: [15, 30], guard_warmup_s: [10, 40]}
  unguarded:
    guard_memory_s: 0
    grid: {latency_s: [0, 0.2]}
  hold:
    predict: false
    grid: {latency_s: [0, 0.2]}
cross_validation:
  adaptive: {tune: [guard_memory_s, guard_warmup_s], never_worse_than: hold, margin: 0.01}
