"""The main job: one online WINFlowNets run on the simulated arm with a fault switch, then its report.

    python -m winflow_ros.main_job --steps 30000 --fault actuator_damage --out runs/demo

Starts the recorder first, then the sim (lockstep), the fault injector and the policy, each as its
own process with the config/ parameter files (`--ros-args --params-file`), all on this job's
ROS_DOMAIN_ID with discovery on localhost. The sim stays paused until the recorder has matched
every publisher, so the bag holds the run from its first message. The policy trains online
(warm-up, then dual training); at `--fault-at` of the budget the job switches the fault through the
fault injector's parameter service (as `ros2 param set` does). At `--steps` env steps it saves the
agent, stops every process (SIGINT, wait, SIGKILL) and writes the report from the bag. Output:
<out>/bag (rosbag2, MCAP), <out>/learning_curve.png, <out>/report.md, <out>/arm_clip.mp4 and .png (the
arm before and after the fault; --no-clip: none), <out>/tensorboard (--tensorboard), <out>/logs/*.log,
<out>/run.json (the command and every node command line) and <out>/checkpoints/winflow_policy.ckpt
(the final agent; periodic ones on the way). docs/policy.md has the details.

Modules: cli (the options), supervisor (start, train, stop), children (the node processes),
monitor (the job's own ROS node), pace (the progress line's rate and ETA), report (the report from the bag).
"""
