# Parameters of the recorder node (winflow_ros/nodes/recorder_node.py); reference: docs/policy.md.
#   ros2 run winflow_ros recorder --ros-args --params-file config/recorder.yaml -p output:=runs/bag1
recorder:
  ros__parameters:
    # Topics to record; known ones (these) are subscribed at start-up with their publishers' QoS,
    # others as soon as the graph shows their type.
    topics: [joint_states, target, fingertip, /clock, joint_commands, fault_events,
             learning/episode, learning/episode_return, learning/phase, learning/adaptation, diagnostics,
             arm_markers]
    storage: mcap          # mcap | sqlite3
    flush_period: 1.0      # s between flushes to disk at most: what a SIGKILL can cost (bag readable as left)
    output: ""             # bag directory to create (must not exist); empty: ./winflow_bag_<date_time>
