# WINFlowNets learning-core defaults: one plain mapping of WINFlowNetsConfig fields.
# GENERATED from winflow_ros/flownets/config.py (the one source of these defaults) by
# `python -m winflow_ros.nodes.policy_params`, which also makes config/policy.yaml; a test keeps them equal.
# docs/learning.md says what each field does and why this value.

# ==== the method ====

# method and seed
variant: winflownets            # winflownets | cflownets | winflownets_v1 | winflownets_v2
seed: 0                         # seeds network initialisation, action sampling and replay sampling

# flow reward R > 0 from the dense Reacher reward r
flow_reward: exp_return         # exp_return: R(tau) = exp(flow_beta * discounted return) | exp_dense | sparse_terminal
flow_beta: 100.0                # exp_return: inverse temperature; log F = flow_beta * F's output (reward units)
discount: 0.95                  # exp_return: gamma; < 1 bootstraps through the 50-step time limit (0.95, not SAC's 0.99: docs/learning.md, "The discount")
target_update_rate: 0.005       # exp_return: Polyak rate of the copy of F that gives the outflow
control_cost: 1.0               # exp_return: edge reward of a retrieved parent, -distance - control_cost |u|^2
reward_temperature: 0.1         # exp_dense: R = exp(r / reward_temperature) per step (additive flows)
sparse_reward_min: 0.01         # sparse_terminal: R = max(1 - final distance, sparse_reward_min)
flow_reward_scale: 1.0          # exp_dense, sparse_terminal: lambda = flow_reward_scale * (flow_actions + 1)
flow_eps: 1.0                   # exp_dense, sparse_terminal: epsilon in log(eps + ...) of inflow and outflow

# sampling
candidate_actions: 1000         # M: uniform candidates per action selection
flow_actions: 4                 # K: uniform actions per state in the flow-matching loss (exp_return: G parents)
outflow_actions: 32             # exp_return: uniform child actions per state in the outflow

# networks (ReLU MLPs)
flow_hidden: 128                # units per hidden layer of F
flow_layers: 2                  # hidden layers of F
flow_layer_norm: true           # LayerNorm before every ReLU of F (with twice the learning rate: docs/learning.md, issue 16)
retrieval_hidden: 128           # units per hidden layer of G
retrieval_layers: 3             # hidden layers of G
matmul_precision: auto          # float32 matrix products: auto (bf16 where the CPU has native bf16, else ieee) | bf16 | ieee

# optimisation (Adam)
flow_lr: 0.002                  # Adam learning rate of F
retrieval_lr: 0.0003            # Adam learning rate of G after the warm-up ramp
retrieval_lr_start: 0.00003     # G's warm-up learning rate ramps linearly from here to retrieval_lr
flow_batch: transitions         # transitions (uniform single steps) | episodes (whole trajectories, CFlowNets)
flow_batch_size: 256            # transitions per flow update (flow_batch: transitions)
flow_batch_episodes: 4          # trajectories per flow update (flow_batch: episodes)
flow_updates_per_episode: 50    # F updates after each dual-phase episode
retrieval_batch_size: 256       # transitions per G update
retrieval_updates_per_episode: 10  # G updates after each training episode

# data and phases
buffer_capacity: 1000000        # transitions per replay buffer
warmup_steps: 2000              # winflownets, winflownets_v2
pretrain_steps: 10000           # cflownets: uniform-action transitions for G's own data set
pretrain_updates: 2000          # cflownets: G updates before it is frozen

# fault detection on G's error (CUSUM) and the reaction to a detection (docs/learning.md, "Adapting to faults")
detector_threshold: 8.0         # CUSUM threshold, in spreads of the log of the watched signal of a fresh episode
detector_drift: 1.0             # CUSUM drift per episode, in spreads (below 3)
detector_min_spread: 0.3        # floor of the CUSUM's spread estimate (log units; an unchanged arm's episodes vary at least this much)
detector_signal: local_sa       # episode: G's error on the fresh episode; familiar: on its transitions where G has data; local: that against G's error on their stored neighbours; local_all: the same on every transition; local_sa: local with the neighbours found by the arm's input (s, a)
detector_min_share: 0.3         # familiar, local, local_sa: episodes with a smaller share of familiar transitions are not tested
detector_min_ratio: 8.0         # local, local_all, local_sa: a rise none of whose episodes since the change point reaches this ratio is not a change (the test re-arms)
reaction: true                  # react to a detection (false: detect only)
adapt_steps: 5000               # env steps of reaction after a detection (0: none)
adapt_recent_fraction: 0.5      # share of each F and G batch drawn from the transitions since the change
adapt_recent_fraction_after: 0.5  # share of each F batch drawn from the transitions since the change after the reaction, until the next detection (0: uniform)
adapt_target_rate: 0.005        # Polyak rate of F's outflow copy while reacting
adapt_retrieval_updates: 50     # G updates per episode while reacting (a short G warm-up on the new arm)
adapt_retrieval_recent_fraction: 0.5  # share of each G batch drawn from the transitions since the change (1: only those, and F's older edges get parents from a G with no data there)
adapt_horizon_power: 0.5        # from a reacting change detection on, until a reacting revert, F's discount is 1 - (1 - discount) * authority^this, authority the actuators' measured effect against the arm's before (a quarter of the torque: 0.975 at 0.95; 0: the discount throughout)
adapt_flow_updates_per_episode: 50  # F updates per episode while reacting
adapt_flow_reset: last          # at a detection, re-initialise F (with its copies and Adam's moments): none, last (its output layer), all (every layer; the buffer and G are kept)
adapt_reset_min_change: 0.1     # adapt_flow_reset only at a detection whose changed_share reaches this (later detections under reduced ROM measured 0.01-0.07: no change of the arm; first ones 0.23-0.42, actuator damage 0.81-0.96)
adapt_react_min_change: 0.1     # a detection whose changed_share is below this is recorded but not reacted to: the reaction in progress, its change point and F stay as they were (0: every detection reacts)

# ==== probes and ablations: their defaults leave the method as it is ====

# flow reward R > 0 from the dense Reacher reward r
flow_beta_tuning: false         # exp_return: tune beta (from flow_beta) to flow_target_entropy of the sampler, as SAC tunes its temperature
flow_target_entropy: -1.0       # flow_beta_tuning: the sampler's differential entropy per action dimension, nats (SAC: -1; uniform: log 2)
flow_beta_lr: 0.0003            # flow_beta_tuning: step on log beta per env step and nat of entropy above the target
inflow_edges: retrieved         # exp_return: observed edge + G's K parents in one inflow | observed (no G) | per_edge

# sampling
greedy_refine_actions: 0        # greedy actions: this many more candidates in a box of one candidate spacing around the argmax (0: none)
greedy_average_rate: 0.0        # greedy actions from an average of F's weights, rate max(this, 1/n) per F update (0: from F)
outflow_sampling: uniform       # exp_return: child actions independent | stratified (one in each cell of a grid of outflow_actions cells)
outflow_local_actions: 0        # exp_return: child actions drawn near a_{t+1}, importance-sampled (0: a_{t+1} is one edge)
outflow_local_width: 0.2        # exp_return: half-width of the box around a_{t+1} they are drawn in
outflow_refine_actions: 0       # exp_return: child actions in the box around the best child found (a local search for the max)

# networks (ReLU MLPs)
flow_heads: 1                   # exp_return: members of F; the flow is their minimum (2: clipped double estimates)
flow_weight_projection: false   # flow_layer_norm: after each F update, every layer feeding a LayerNorm back to its initial norm

# optimisation (Adam)
flow_nstep: 1                   # exp_return: outflow of s' from n - 1 stored steps of its episode, then F's soft value
flow_recency: 1.0               # ERE's eta: F update k of K in an episode draws from the newest max(N eta^(1000 k / K), flow_recency_min) of N transitions (1: uniform)
flow_recency_min: 5000          # ERE's c_min: the smallest recent window of F's batches (flow_recency < 1)

# fault detection on G's error (CUSUM) and the reaction to a detection (docs/learning.md, "Adapting to faults")
adapt_share_follows_change: false  # scale adapt_recent_fraction_after by the share of the arm's transitions the change made G's model miss, measured at the detection (all under actuator damage, the steps at the new stop under reduced ROM)
adapt_stale_inflow: both        # from a detection on, F's inflow at steps from before the change: both (the observed edge and G's parents), observed (the observed edge only: G follows the arm since the change), retrieved (G's parents only), familiar (both where the step's child state lies near data since the change, else observed)
adapt_sampling_temperature: 1.0  # training actions drawn from softmax(beta F / this) while reacting (1: as always)
