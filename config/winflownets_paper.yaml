# Preset: the paper-faithful WINFlowNets setting (CFlowNets-style additive flows over whole episodes),
# the project's default before the exp_return flow reward. It reproduces the earlier record
# (docs/results/normal: WINFlowNets -10.71 at 100k steps, the zero-torque level) with one flag:
#   python -m winflow_ros.benchmark --methods winflownets ... --flownets-config config/winflownets_paper.yaml
#   scripts/run.sh --learning-config config/winflownets_paper.yaml
# Every WINFlowNetsConfig field is listed, so the preset does not move when the defaults do
# (docs/learning.md has what each field does).

variant: winflownets
seed: 0

flow_reward: exp_dense          # additive per-step flow reward R = exp(r / reward_temperature)
flow_beta: 30.0                 # (exp_return only)
flow_beta_tuning: false         # (exp_return only)
flow_target_entropy: -1.0
flow_beta_lr: 0.0003
discount: 0.99                  # (exp_return only)
target_update_rate: 0.005       # (exp_return only)
control_cost: 1.0               # (exp_return only)
inflow_edges: retrieved         # (exp_return only)
reward_temperature: 0.1
sparse_reward_min: 0.01
flow_reward_scale: 1.0          # lambda = flow_reward_scale * (flow_actions + 1), CFlowNets' scale
flow_eps: 1.0                   # CFlowNets' epsilon

candidate_actions: 1000
greedy_average_rate: 0.0         # greedy actions from F itself (the paper)
greedy_refine_actions: 0         # the argmax over the M candidates only (the paper)
flow_actions: 32                # K (exp_dense: uniform actions of inflow and outflow)
outflow_actions: 8              # (exp_return only)
outflow_sampling: uniform       # (exp_return only)
outflow_local_actions: 0        # exp_return: child actions drawn near a_{t+1}, importance-sampled (0: a_{t+1} is one edge)
outflow_local_width: 0.2        # exp_return: half-width of the box around a_{t+1} they are drawn in
outflow_refine_actions: 0

flow_hidden: 128
flow_layers: 2
flow_heads: 1
flow_layer_norm: false
flow_weight_projection: false
retrieval_hidden: 128
retrieval_layers: 3
matmul_precision: ieee          # full float32 (the preset reproduces the earlier runs bitwise)

flow_lr: 0.0003
retrieval_lr: 0.0003
retrieval_lr_start: 0.00003
flow_batch: episodes            # whole trajectories, as CFlowNets samples them
flow_batch_size: 256            # (flow_batch: transitions only)
flow_batch_episodes: 4
flow_updates_per_episode: 4
flow_nstep: 1
flow_recency: 1.0
flow_recency_min: 5000
retrieval_batch_size: 256
retrieval_updates_per_episode: 10

buffer_capacity: 1000000
warmup_steps: 10000
pretrain_steps: 10000
pretrain_updates: 2000

# fault detection on G's error (CUSUM) and the reaction to a detection (docs/learning.md, "Adapting to faults")
detector_threshold: 8.0         # CUSUM threshold, in spreads of the log of the watched signal of a fresh episode
detector_drift: 1.0             # CUSUM drift per episode, in spreads (below 3)
detector_min_spread: 0.3        # floor of the CUSUM's spread estimate (log units; an unchanged arm's episodes vary at least this much)
detector_signal: local_sa       # episode: G's error on the fresh episode; familiar: on its transitions where G has data; local: that against G's error on their stored neighbours; local_all: the same on every transition; local_sa: local with the neighbours found by the arm's input (s, a)
detector_min_share: 0.3         # familiar, local, local_sa: episodes with a smaller share of familiar transitions are not tested
detector_min_ratio: 4.0         # local, local_all, local_sa: a rise none of whose episodes since the change point reaches this ratio is not a change (the test re-arms)
reaction: false               # react to a detection (false: detect only)
adapt_steps: 5000               # env steps of reaction after a detection (0: none)
adapt_recent_fraction: 0.5      # share of each F and G batch drawn from the transitions since the change
adapt_recent_fraction_after: 0.0  # share of each F batch drawn from the transitions since the change after the reaction, until the next detection (0: uniform)
adapt_share_follows_change: false  # scale adapt_recent_fraction_after by the share of the arm's transitions the change made G's model miss, measured at the detection (all under actuator damage, the steps at the new stop under reduced ROM)
adapt_target_rate: 0.005        # Polyak rate of F's outflow copy while reacting
adapt_retrieval_updates: 50     # G updates per episode while reacting (a short G warm-up on the new arm)
adapt_retrieval_recent_fraction: 1.0  # share of each G batch drawn from the transitions since the change
adapt_stale_inflow: both        # from a detection on, F's inflow at steps from before the change: both (the observed edge and G's parents), observed (the observed edge only: G follows the arm since the change), retrieved (G's parents only), familiar (both where the step's child state lies near data since the change, else observed)
adapt_sampling_temperature: 1.0 # training actions drawn from softmax(beta F / this) while reacting (1: as always)
adapt_horizon_power: 0.0        # from a reacting change detection on, until a reacting revert, F's discount is 1 - (1 - discount) * authority^this, authority the actuators' measured effect against the arm's before (a quarter of the torque: 0.975 at 0.95; 0: the discount throughout)
adapt_flow_updates_per_episode: 4   # F updates per episode while reacting
adapt_flow_reset: none          # at a detection, re-initialise F (with its copies and Adam's moments): none, last (its output layer), all (every layer; the buffer and G are kept)
adapt_reset_min_change: 0.1     # adapt_flow_reset only at a detection whose changed_share reaches this (later detections under reduced ROM measured 0.01-0.07: no change of the arm; first ones 0.23-0.42, actuator damage 0.81-0.96)
adapt_react_min_change: 0.0     # a detection whose changed_share is below this is recorded but not reacted to: the reaction in progress, its change point and F stay as they were (0: every detection reacts)
