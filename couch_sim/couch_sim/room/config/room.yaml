# The treatment room's parameters, in the ROS 2 parameter-file format: one section per node
# name. couch_room passes this file to every node (--ros-args --params-file); the model and
# the ports are set on the command line by couch_room itself.
couch_plant:
  ros__parameters:
    publish_rate_hz: 100.0    # the controller reads the state at its 100 Hz
    busy_wait_s: 0.0         # sleep between steps: the room's processes share the cores
    thread_priority: 50      # SCHED_FIFO where allowed (off by default: 0)
couch_bridge:
  ros__parameters:
    baud: 921600             # the mock device runs at the same rate
    thread_priority: 50      # and at the same priority
couch_controller:
  ros__parameters:
    control_rate_hz: 100.0
    thread_priority: 40      # below the couch's own loops
    enable_timeout_s: 0.5
    state_timeout_s: 0.5     # seven processes share the machine's cores in the room
    directions: [lateral, longitudinal, vertical]
    predictor: adaptive      # competing predictors weighted by their recent error
    lag_s: 0.2
couch_imaging:
  ros__parameters:
    random_error_mm: 5.0     # a realistic setup error: up to 5 mm
    random_error_deg: 2.0    # and 2 degrees about each axis
    seed: 11
    noise_mm: 0.1            # imaging uncertainty (2 sd per axis)
    noise_deg: 0.5
    tolerance_mm: 0.5
    tolerance_deg: 1.0
    max_attempts: 3
couch_record:
  ros__parameters:
    storage: mcap
    split_duration_s: 0.9
    nice: -10                # its share of the cores against ordinary processes: preempted,
                             # it lost messages (real-time, it took time from the loops)
couch_replay:
  ros__parameters:
    thread_priority: 50
    rate: 1.0
