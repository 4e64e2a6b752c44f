# WINFlowNets learning-core defaults: one plain mapping of WINFlowNetsConfig fields
# (winflow_ros/flownets/config.py; docs/learning.md says what each does and why this value).
# The policy node's ROS parameter file is made from the same fields. A test keeps this file
# equal to the dataclass defaults.

# method and seed
variant: winflownets            # winflownets | cflownets | winflownets_v1 | winflownets_v2
seed: 0

# flow reward R > 0 from the dense Reacher reward r
flow_reward: exp_dense          # exp_dense: R = exp(r / reward_temperature) per step | sparse_terminal (CFlowNets)
reward_temperature: 0.1
sparse_reward_min: 0.01         # sparse_terminal: R = max(1 - final distance, sparse_reward_min)
flow_reward_scale: 1.0          # lambda = flow_reward_scale * (flow_actions + 1)
flow_eps: 1.0                   # epsilon in log(eps + ...) of inflow and outflow

# sampling
candidate_actions: 1000         # M: uniform candidates per action selection
flow_actions: 32                # K: uniform actions per state in the flow-matching loss

# networks (ReLU MLPs)
flow_hidden: 128
flow_layers: 2
retrieval_hidden: 128
retrieval_layers: 3

# optimisation (Adam)
flow_lr: 0.0003
retrieval_lr: 0.0003
retrieval_lr_start: 0.00003     # G's warm-up learning rate ramps linearly from here to retrieval_lr
flow_batch_episodes: 4          # trajectories per flow update
flow_updates_per_episode: 4
retrieval_batch_size: 256
retrieval_updates_per_episode: 10

# data and phases
buffer_capacity: 1000000        # transitions per replay buffer
warmup_steps: 10000             # winflownets, winflownets_v2
pretrain_steps: 10000           # cflownets: uniform-action transitions for G's own data set
pretrain_updates: 2000          # cflownets: G updates before it is frozen
