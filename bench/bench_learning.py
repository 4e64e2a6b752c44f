"""Speed, memory and learning figures of the WINFlowNets learning core (one CPU thread).

Run from the repository root:
  .venv/bin/python bench/bench_learning.py throughput [--dual-steps 3000] [--sac-steps 3000] [--rounds 6]
  .venv/bin/python bench/bench_learning.py latency [--calls 5000]
  .venv/bin/python bench/bench_learning.py memory [--save-to /tmp/mem.ckpt]
  .venv/bin/python bench/bench_learning.py compare --steps 20000 --eval-every 2000 --seeds 0 1 2 \
      --config default: --config bigger_batch_K:flow_batch_episodes=16,flow_actions=99
  .venv/bin/python bench/bench_learning.py greedy --steps 100000 --eval-every 2500 --seeds 0 1 2 \
      --config avg:flow_layer_norm=true,flow_lr=0.002,greedy_average_rate=0.0001 [--jobs 3] [--out FILE]
  .venv/bin/python bench/bench_learning.py agents results/normal/runs/*/agent-*.ckpt [--episodes 20] [--candidates M] [--refine N]
  .venv/bin/python bench/bench_learning.py precision [results/normal/runs/*/agent-*.ckpt]
  .venv/bin/python bench/bench_learning.py outflow AGENT.ckpt ... [--states 256]
  .venv/bin/python bench/bench_learning.py curves CURVES.json ... [--reference NAME] [--merge NEW=OLD1,OLD2]
  .venv/bin/python bench/bench_learning.py all        (throughput, latency, memory)
docs/learning.md has the commands and figures of the measurements it reports.

throughput: env steps per second including every update, of the default config on ReacherFaultEnv,
in warm-up and in dual training, beside SB3 SAC (default hyperparameters) measured in the same
process after its learning_starts; the dual-phase learners and SAC are measured in --rounds turns
(A, B, C, A, B, C, ...), so the machine's changing load falls on all of them alike. latency: act()
for one state at the default M (and other M for the choice of M), p50/p99. memory: peak RSS of a process that fills a 1M-transition buffer and then
trains from it (getrusage maxrss, in a child process so nothing else is counted). compare: learning
curves of named configs (default + field=value changes) over seeds, evaluated on the dense return,
with the sampled training episodes' return beside the greedy one. greedy: one training run per
seed of a config with greedy_average_rate, its greedy policy evaluated at every point twice on the
same episodes with the same candidate draws, from F and from the average of F's weights (the run
is one, so the difference is the average's alone). agents: greedy and sampled
returns of saved agents on the evaluation episodes (at their M or another), and the sampler's
differential entropy on their greedy states (against SAC's target of -dim(A)). curves: compare's table again, from the curves
that compare runs wrote (--out), several rounds together. precision: what `matmul_precision: bf16` computes
on this CPU, against float32 and against factors really rounded to bfloat16, on F's log-flows over
the M candidates and on a gradient (saved agents, or a fresh one). outflow: how well n child actions
estimate the soft value of the outflow, (1/beta) log E_U exp(beta f_target(s', a')), on stored
next states of saved agents, against a 128 x 128 grid over the action box: bias, noise and the
spread of the per-state bias for n uniform actions (F's estimator) and for n actions stratified on
a grid of cells (one uniform draw per cell), beside how narrow the peak of f over the actions is.
"""
from __future__ import annotations

import argparse
import collections
import contextlib
import copy
import json
import math
import multiprocessing
import os
import resource
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from winflow_ros.env import task  # noqa: E402
from winflow_ros.env.gym_env import make_env  # noqa: E402
from winflow_ros.analysis import metrics  # noqa: E402
from winflow_ros.analysis.metrics import SAMPLED_EPISODES  # noqa: E402
from winflow_ros.flownets import WINFlowNetsAgent, WINFlowNetsConfig  # noqa: E402
from winflow_ros.flownets.networks import NATIVE_BF16_FLAGS, cpu_flags, matmul_precision, resolve_precision  # noqa: E402
from winflow_ros.flownets.losses.exp_return import child_action_draws, grid_shape  # noqa: E402
from winflow_ros.benchmark.report import reference_levels  # noqa: E402
from winflow_ros.flownets.acting import select_action  # noqa: E402
from winflow_ros.flownets.trainer import evaluate, run_episode  # noqa: E402
from winflow_ros.flownets.temperature import sampler_entropy  # noqa: E402
from winflow_common.processes import die_with_parent  # noqa: E402

DEFAULTS = Path(__file__).resolve().parents[1] / "config" / "winflownets.yaml"
STATE_DIM, ACTION_DIM = task.OBSERVATION_SIZE, task.ACTION_SIZE
EVAL_SEED = task.EVAL_SEED  # evaluation episodes reset with EVAL_SEED + i: the same targets for every config


def default_config() -> WINFlowNetsConfig:
    return WINFlowNetsConfig.from_yaml(DEFAULTS)


def parse_value(text: str) -> Any:
    """A field value from the command line: true/false, int, float or string."""
    if text in ("true", "false"):
        return text == "true"
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def parse_changes(text: str) -> dict[str, Any]:
    """'field=value,field=value' -> {field: value}."""
    pairs = [item.split("=", 1) for item in text.split(",") if item]
    return {key: parse_value(value) for key, value in pairs}


def parse_config(spec: str, base: WINFlowNetsConfig | None = None) -> tuple[str, WINFlowNetsConfig]:
    """'name:field=value,field=value' -> (name, base config (default: config/winflownets.yaml) with those changes)."""
    name, _, changes = spec.partition(":")
    return name, (default_config() if base is None else base).replace(**parse_changes(changes))


# ------------------------------------------------------------------------------------ throughput
class Rate:
    """Env steps per wall second and per CPU second of this (single-threaded) process, summed over
    the measured stretches of one learner.

    Beside other processes the wall rate is what the OS left this one; the CPU rate is the work itself,
    so ratios of CPU rates compare two learners fairly on a loaded machine (this project's usual case).
    """

    def __init__(self) -> None:
        self.steps, self.wall_s, self.cpu_s = 0, 0.0, 0.0

    def measure(self, advance: Callable[[int], int], steps: int) -> None:
        """Time advance(steps) (which returns the env steps it took) and add it."""
        wall, cpu = time.perf_counter(), time.process_time()
        self.steps += advance(steps)
        self.wall_s += time.perf_counter() - wall
        self.cpu_s += time.process_time() - cpu

    @property
    def wall(self) -> float:
        return self.steps / self.wall_s

    @property
    def cpu(self) -> float:
        return self.steps / self.cpu_s

    def __truediv__(self, other: Rate) -> tuple[float, float]:
        return self.wall / other.wall, self.cpu / other.cpu

    def __str__(self) -> str:
        return f"{self.wall:8.1f} env steps/s ({self.cpu:.1f} per CPU second)"


def flow_stepper(config: WINFlowNetsConfig, seed: int, warmup: int | None = None) -> Callable[[int], int]:
    """advance(steps) of an agent on its env: whole episodes until `steps` more env steps (every update
    included). With warmup, a warm-up of that many steps (not timed) first fills the buffer, so the
    stepper measures the dual phase."""
    env = make_env(seed=seed)
    agent = WINFlowNetsAgent(config if warmup is None else config.replace(warmup_steps=warmup), STATE_DIM, ACTION_DIM)
    if warmup is not None:
        while agent.phase != "dual":
            run_episode(env, agent)
    phase = agent.phase

    def advance(steps: int) -> int:
        begin = agent.env_steps
        while agent.env_steps - begin < steps:
            run_episode(env, agent)
            if agent.phase != phase:  # measure one phase only
                raise RuntimeError(f"phase changed from {phase} to {agent.phase} during the measurement")
        return agent.env_steps - begin

    return advance


def sac_stepper(seed: int, precision: str | None = None) -> Callable[[int], int]:
    """SB3 SAC with its default hyperparameters past learning_starts, and advance(steps): `steps` more
    env steps with every update (learn() resumed; the episode in progress goes on). precision: the
    matrix-product precision of its steps (None: PyTorch's default)."""
    from stable_baselines3 import SAC

    model = SAC("MlpPolicy", make_env(seed=seed), seed=seed, device="cpu")
    model.learn(total_timesteps=model.learning_starts)

    def advance(steps: int) -> int:
        begin = model.num_timesteps
        with matmul_precision(precision) if precision else contextlib.nullcontext():
            model.learn(total_timesteps=steps, reset_num_timesteps=False)
        return model.num_timesteps - begin

    return advance


def interleaved_rates(steppers: dict[str, tuple[Callable[[int], int], int]], rounds: int) -> dict[str, Rate]:
    """Each learner's rate (name: (advance, total steps)), measured in `rounds` stretches taken in turn
    (A, B, C, A, B, C, ...), so a change of the machine's load or clock during the run falls on every
    learner alike."""
    rates = {name: Rate() for name in steppers}
    for _ in range(rounds):
        for name, (advance, steps) in steppers.items():
            rates[name].measure(advance, max(1, steps // rounds))
    return rates


def bench_throughput(args: argparse.Namespace) -> None:
    config = default_config()
    load = ", ".join(f"{value:.2f}" for value in os.getloadavg())
    print(f"load average {load} on {os.cpu_count()} cores (other processes share them)")
    batch = (f"{config.flow_batch_size} transitions" if config.flow_batch == "transitions"
             else f"{config.flow_batch_episodes} episodes")
    print(f"throughput (1 thread), default config: flow reward {config.flow_reward}, M={config.candidate_actions} "
          f"K={config.flow_actions}, batches of {batch} x {config.flow_updates_per_episode} flow updates/episode, "
          f"{config.retrieval_updates_per_episode} G updates/episode, F {config.flow_layers}x{config.flow_hidden}, "
          f"G {config.retrieval_layers}x{config.retrieval_hidden}")
    precision = resolve_precision(config.matmul_precision)
    native = "yes" if NATIVE_BF16_FLAGS & cpu_flags() else "no"
    print(f"matmul_precision {config.matmul_precision} -> {precision} on this CPU (native bf16 products: {native})")
    warm = Rate()
    warm.measure(flow_stepper(config, seed=0), args.warmup_steps)
    print(f"  WINFlowNets warm-up phase : {warm} over {args.warmup_steps} steps")
    # The other precision on this CPU: what `auto` chose against (docs/benchmarks.md, "Precision by CPU").
    other = "ieee" if precision == "bf16" else "bf16"
    flows = {"dual": config, other: config.replace(matmul_precision=other)}
    flows.update(parse_config(spec) for spec in args.config or [])
    steppers = {name: (flow_stepper(candidate, seed=0, warmup=1000), args.dual_steps)
                for name, candidate in flows.items()}
    steppers["SAC"] = (sac_stepper(seed=0), args.sac_steps)
    if precision == "bf16":
        # The same reduced-precision matrix products given to SAC: how much of the ratio is that setting.
        steppers["SAC bf16"] = (sac_stepper(seed=0, precision="bf16"), args.sac_steps)
    print(f"  measured in {args.rounds} rounds, each learner in turn ({args.dual_steps} dual steps per config, "
          f"{args.sac_steps} SAC steps after learning_starts)")
    rates = interleaved_rates(steppers, args.rounds)
    sac = rates["SAC"]
    print(f"  WINFlowNets dual phase    : {rates['dual']} (target: 1.5x SB3 SAC)")
    print(f"  SB3 SAC (defaults)        : {sac}")
    print("  ratio dual / SAC          : {:8.2f} (per CPU second {:.2f})".format(*rates["dual"] / sac))
    for name in list(flows)[1:]:
        print("  WINFlowNets dual, {:8s}: {}; ratio to SAC {:.2f} (per CPU second {:.2f})".format(
            name, rates[name], *rates[name] / sac))
    if "SAC bf16" in rates:
        print("  SB3 SAC, bf16 matmuls     : {}; ratio at equal precision {:.2f} (per CPU second {:.2f})".format(
            rates["SAC bf16"], *rates["dual"] / rates["SAC bf16"]))


# ------------------------------------------------------------------------------------ latency
def act_latencies(agent: WINFlowNetsAgent, calls: int, deterministic: bool) -> tuple[np.ndarray, np.ndarray]:
    """(wall, thread CPU) milliseconds of each act() call on one state.

    Wall time includes any time the OS gives the core to another process; CPU time is the work of
    the call itself, which is what a dedicated core would see.
    """
    env = make_env(seed=0)
    obs, _ = env.reset(seed=0)
    for _ in range(50):  # warm the allocator and caches
        agent.act(obs, deterministic)
    wall, cpu = np.empty(calls), np.empty(calls)
    for index in range(calls):
        started, started_cpu = time.perf_counter_ns(), time.thread_time_ns()
        agent.act(obs, deterministic)
        cpu[index] = time.thread_time_ns() - started_cpu
        wall[index] = time.perf_counter_ns() - started
    return wall * 1e-6, cpu * 1e-6


def bench_latency(args: argparse.Namespace) -> None:
    config = default_config().replace(warmup_steps=0)  # dual phase: every act() evaluates F on M candidates
    load = ", ".join(f"{value:.2f}" for value in os.getloadavg())
    print(f"action selection latency for one state (1 thread, {args.calls} calls, ms; "
          f"load average {load} on {os.cpu_count()} cores)")
    for candidates in sorted({250, 500, 1000, 2000, config.candidate_actions}):
        agent = WINFlowNetsAgent(config.replace(candidate_actions=candidates), STATE_DIM, ACTION_DIM)
        for deterministic in (False, True):
            wall, cpu = act_latencies(agent, args.calls, deterministic)
            label = "argmax" if deterministic else "sample"
            marker = "  <- default M" if candidates == config.candidate_actions else ""
            print(f"  M={candidates:5d} {label}: wall p50 {np.percentile(wall, 50):.3f} p99 {np.percentile(wall, 99):.3f}"
                  f" | CPU p50 {np.percentile(cpu, 50):.3f} p99 {np.percentile(cpu, 99):.3f}{marker}")


# ------------------------------------------------------------------------------------ precision
def greedy_states(agent: WINFlowNetsAgent, count: int) -> torch.Tensor:
    """(count, S) states the agent's greedy policy visits on the evaluation episodes."""
    env, states = make_env(seed=EVAL_SEED), []
    for index in range(count // 50 + 1):
        obs, _ = env.reset(seed=EVAL_SEED + index)
        for _ in range(50):
            states.append(obs)
            obs, *_ = env.step(agent.act(obs, deterministic=True))
    return torch.from_numpy(np.asarray(states[:count], dtype=np.float32))


def rounded_to_bf16(flow: torch.nn.Module) -> torch.nn.Module:
    """A copy of F whose Linear layers round their weights and inputs to bfloat16 and sum in float32:
    what bf16 matrix products compute, emulated exactly in float32."""
    class Bf16Linear(torch.nn.Linear):
        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return torch.nn.functional.linear(x.bfloat16().float(), self.weight.bfloat16().float(), self.bias)

    clone = copy.deepcopy(flow)
    for module in clone.modules():
        if type(module) is torch.nn.Linear:
            module.__class__ = Bf16Linear
    return clone


def precision_figures(agent: WINFlowNetsAgent, states: torch.Tensor) -> dict[str, float]:
    """bf16 mode and emulated bf16 rounding against float32: log-flow errors in nats (x the sampler's
    scale) over M candidates per state, argmax agreement, and a gradient's relative error."""
    scale, candidates = agent.sampling_scale, agent.config.candidate_actions  # the tuned beta, if tuned
    generator = torch.Generator().manual_seed(0)
    actions = torch.rand((states.shape[0], candidates, ACTION_DIM), generator=generator) * 2.0 - 1.0
    emulated = rounded_to_bf16(agent.flow)
    with torch.inference_mode():
        with matmul_precision("ieee"):
            exact = agent.flow(states.unsqueeze(1), actions)
            rounded = emulated(states.unsqueeze(1), actions)
        with matmul_precision("bf16"):
            mode = agent.flow(states.unsqueeze(1), actions)

    def gradient(precision: str) -> torch.Tensor:
        agent.flow.zero_grad()
        with matmul_precision(precision):
            agent.flow(states.unsqueeze(1), actions[:, :33]).mean().backward()
        return torch.cat([parameter.grad.flatten() for parameter in agent.flow.parameters()])

    exact_gradient, mode_gradient = gradient("ieee"), gradient("bf16")
    agent.flow.zero_grad()
    figures = {"log-flow magnitude |f| (median)": float(exact.abs().median())}
    for label, other in (("bf16 mode", mode), ("bf16 rounding, emulated", rounded)):
        error = (other - exact) * scale
        figures[f"{label}: max |error| (nats)"] = float(error.abs().max())
        figures[f"{label}: per-state error std (nats, median)"] = float(error.std(dim=1).median())
        figures[f"{label}: argmax agrees (share of states)"] = float(
            (other.argmax(dim=1) == exact.argmax(dim=1)).float().mean())
    figures["bf16 mode: gradient relative error"] = float(
        (mode_gradient - exact_gradient).norm() / exact_gradient.norm())
    figures["spread of the log-flows over candidates (nats, median)"] = float((exact * scale).std(dim=1).median())
    return figures


def bench_precision(args: argparse.Namespace) -> None:
    native = "yes" if NATIVE_BF16_FLAGS & cpu_flags() else "no"
    print(f"matmul_precision bf16 against float32 on this CPU (native bf16 products: {native}); "
          f"{args.states} greedy states of the evaluation episodes, M candidates each")
    if args.paths:
        agents = [(path, WINFlowNetsAgent.load(path)) for path in args.paths]
    else:
        agents = [("a fresh agent (untrained F)", WINFlowNetsAgent(default_config().replace(warmup_steps=0),
                                                                   STATE_DIM, ACTION_DIM))]
    for label, agent in agents:
        print(f"  {label} ({agent.env_steps} env steps, runs at {agent.precision}):")
        for name, value in precision_figures(agent, greedy_states(agent, args.states)).items():
            print(f"    {name:58s} {value:10.3g}")


# ------------------------------------------------------------------------------------ memory
OUTFLOW_DRAWS = 8  # draws of each estimator per state


def outflow_figures(agent: WINFlowNetsAgent, states: int, repeats: int = OUTFLOW_DRAWS) -> None:
    """The outflow's soft-value estimators on `states` stored next states of the agent, printed."""
    beta, target = agent.flow_beta, agent.flow_update.target_flow
    next_obs = torch.as_tensor(agent.flow_buffer.sample_steps(states, np.random.default_rng(0)).next_obs).reshape(states, -1)
    side = 128
    axis = (torch.arange(side, dtype=torch.float32) + 0.5) / side * 2.0 - 1.0
    grid = torch.cartesian_prod(axis, axis)
    generator = torch.Generator().manual_seed(0)
    with torch.inference_mode(), matmul_precision(agent.precision):
        values = torch.stack([target(state.view(1, -1), grid) for state in next_obs])         # (states, side^2)
        truth = (torch.logsumexp(beta * values, dim=1) - math.log(grid.shape[0])) / beta
        peak, quantiles = values.max(dim=1).values, torch.quantile(values, torch.tensor([0.5, 0.9, 0.99]), dim=1)
        print(f"  f over the action box (median over states, reward units): max - median {float((peak - quantiles[0]).median()):.3f}, "
              f"max - p90 {float((peak - quantiles[1]).median()):.3f}, max - p99 {float((peak - quantiles[2]).median()):.4f}, "
              f"max - soft value {float((peak - truth).median()):.4f}")
        draws = {f"uniform {n}": (lambda n=n: child_action_draws((states,), n, 2, False, generator)) for n in (8, 16, 32, 64)}
        draws.update({"stratified {}x{}".format(*grid_shape(n, 2)): (lambda n=n: child_action_draws((states,), n, 2, True, generator))
                      for n in (16, 24, 32, 64)})
        for name, draw in draws.items():
            errors = []
            for _ in range(repeats):
                actions = draw()
                estimate = (torch.logsumexp(beta * target(next_obs.unsqueeze(1), actions), dim=1) - math.log(actions.shape[1])) / beta
                errors.append(estimate - truth)
            error = torch.stack(errors)                                                          # (repeats, states)
            print(f"  {name:16s}: bias {float(error.mean()):+.4f}, rmse {float(error.pow(2).mean().sqrt()):.4f}, noise sd "
                  f"{float(error.std(dim=0).mean()):.4f}, sd of the per-state bias {float(error.mean(dim=0).std()):.4f}")


def bench_outflow(args: argparse.Namespace) -> None:
    print(f"the outflow's soft value from n child actions, against a 128 x 128 grid over the action box, on "
          f"{args.states} stored next states (reward units; {OUTFLOW_DRAWS} draws per state)")
    for path in args.paths:
        agent = WINFlowNetsAgent.load(path)
        print(f"{path}: {agent.env_steps} env steps, flow_beta {agent.flow_beta:.0f}")
        outflow_figures(agent, args.states)


def rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: kB


def memory_child(transitions: int, episodes: int, save_to: str | None) -> None:
    """Runs in its own process: a default agent, its buffer filled with `transitions`, then training."""
    torch.set_num_threads(1)
    config = default_config().replace(warmup_steps=0)
    agent = WINFlowNetsAgent(config, STATE_DIM, ACTION_DIM)
    print(f"  after imports + agent      : max RSS {rss_mb():7.1f} MB")
    rng = np.random.default_rng(0)
    buffer = agent.flow_buffer
    chunk = rng.standard_normal((50, STATE_DIM)).astype(np.float32)
    action = rng.uniform(-1, 1, (50, ACTION_DIM)).astype(np.float32)
    for index in range(transitions):
        step = index % 50
        buffer.add(chunk[step], action[step], -0.5, chunk[(step + 1) % 50], 0.2, step == 49)
        if step == 49:
            buffer.close_episode()
    print(f"  buffer filled ({buffer.size} transitions, {buffer.episodes} episodes): max RSS {rss_mb():7.1f} MB")
    env = make_env(seed=0)
    started = time.perf_counter()
    for _ in range(episodes):
        run_episode(env, agent)
    print(f"  after {episodes} training episodes ({time.perf_counter() - started:.1f} s): max RSS {rss_mb():7.1f} MB")
    if save_to:
        agent.save(save_to)
        size = Path(save_to).stat().st_size / 2**20
        print(f"  after saving a checkpoint ({size:.0f} MB): max RSS {rss_mb():7.1f} MB")


def load_child(path: str, episodes: int) -> None:
    """Runs in its own process: load the checkpoint memory_child saved, then keep training."""
    torch.set_num_threads(1)
    agent = WINFlowNetsAgent.load(path)
    print(f"  fresh process, checkpoint loaded ({agent.buffer_size} transitions): max RSS {rss_mb():7.1f} MB")
    env = make_env(seed=1)
    for _ in range(episodes):
        run_episode(env, agent)
    print(f"  after {episodes} more training episodes: max RSS {rss_mb():7.1f} MB")


def bench_memory(args: argparse.Namespace) -> None:
    print(f"peak memory of a training run with a {args.transitions}-transition buffer (child processes)")
    command = [sys.executable, __file__, "memory-child", "--transitions", str(args.transitions),
               "--episodes", str(args.episodes)]
    if args.save_to:
        command += ["--save-to", args.save_to]
    subprocess.run(command, check=True)
    if args.save_to:
        subprocess.run([sys.executable, __file__, "load-child", args.save_to, "--episodes", str(args.episodes)], check=True)


# ------------------------------------------------------------------------------------ learning
def learning_run(job: tuple[str, dict[str, Any], int, int, int]) -> dict[str, Any]:
    """Train one config with one seed; evaluate (10 deterministic episodes) every eval_every steps."""
    name, values, seed, steps, eval_every = job
    torch.set_num_threads(1)
    config = WINFlowNetsConfig.from_dict({**values, "seed": seed})
    env, eval_env = make_env(seed=seed), make_env(seed=EVAL_SEED)
    agent = WINFlowNetsAgent(config, STATE_DIM, ACTION_DIM)
    curve, betas, sampled, started, next_eval = [], [], [], time.perf_counter(), eval_every
    while agent.env_steps < steps:
        sampled.append(run_episode(env, agent).episode_return)
        if agent.env_steps >= next_eval:
            mean, _ = evaluate(eval_env, agent, episodes=10, seed=EVAL_SEED)
            curve.append((agent.env_steps, mean))
            betas.append((agent.env_steps, agent.flow_beta))
            next_eval += eval_every
    seconds = time.perf_counter() - started
    sampled_final = statistics.fmean(sampled[-SAMPLED_EPISODES:])
    tuned = f", flow_beta {agent.flow_beta:.1f}" if config.flow_beta_tuning else ""
    print(f"  {name} seed {seed}: last evals {[round(m, 2) for _, m in curve[-3:]]}, last {SAMPLED_EPISODES} "
          f"sampled training episodes {sampled_final:.2f}{tuned} ({seconds:.0f} s)", flush=True)
    return {"name": name, "seed": seed, "curve": curve, "flow_beta": betas, "sampled_final": sampled_final,
            "seconds": seconds}


def training_runs(worker: Callable[[tuple[str, dict[str, Any], int, int, int]], dict[str, Any]],
                  configs: list[tuple[str, WINFlowNetsConfig]], args: argparse.Namespace) -> list[dict[str, Any]]:
    """worker's run of every config and seed in args.seeds (args.steps, args.eval_every), in args.jobs
    processes, after the reference levels of the evaluation episodes."""
    jobs = [(name, config.to_dict(), seed, args.steps, args.eval_every) for name, config in configs for seed in args.seeds]
    for label, value in reference_levels("normal", EVAL_SEED, 10).items():
        print(f"  reference, {label}: {value:.2f}")
    if args.jobs <= 1:
        return [worker(job) for job in jobs]
    # Workers die with this process: a killed bench must not leave its runs training.
    with multiprocessing.get_context("spawn").Pool(args.jobs, die_with_parent, (os.getpid(),)) as pool:
        return pool.map(worker, jobs, chunksize=1)  # one run per task: no idle worker at the end


class GreedyPolicy:
    """The argmax of one flow network over the agent's M candidates, drawn from a generator of its own."""

    def __init__(self, agent: WINFlowNetsAgent, network: torch.nn.Module, seed: int) -> None:
        self._agent, self._network = agent, network
        self._generator = torch.Generator().manual_seed(seed)

    def act(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        agent = self._agent
        return select_action(self._network, np.asarray(obs, np.float32), agent.action_dim, agent.config.candidate_actions,
                             agent.sampling_scale, False, True, self._generator, agent.precision,
                             agent.config.greedy_refine_actions)


def greedy_run(job: tuple[str, dict[str, Any], int, int, int]) -> dict[str, Any]:
    """Train one config with greedy_average_rate; at every point evaluate F's argmax and its average's."""
    name, values, seed, steps, eval_every = job
    torch.set_num_threads(1)
    config = WINFlowNetsConfig.from_dict({**values, "seed": seed})
    if config.greedy_average_rate == 0.0:
        raise ValueError(f"config {name} has no greedy_average_rate: there is no average to compare")
    env, eval_env = make_env(seed=seed), make_env(seed=EVAL_SEED)
    agent = WINFlowNetsAgent(config, STATE_DIM, ACTION_DIM)
    points, started, next_eval = [], time.perf_counter(), eval_every
    while agent.env_steps < steps:
        run_episode(env, agent)
        if agent.env_steps >= next_eval:
            # Both networks see the same candidates: one seed per point, from (seed, step).
            draws = int(np.random.SeedSequence([seed, agent.env_steps]).generate_state(1)[0])
            returns = [evaluate(eval_env, GreedyPolicy(agent, network, draws), episodes=10, seed=EVAL_SEED)[0]
                       for network in (agent.flow, agent.greedy_flow)]
            points.append((agent.env_steps, *returns))
            next_eval += eval_every
    seconds = time.perf_counter() - started
    print(f"  {name} seed {seed}: last points (step, F, average) {[tuple(round(v, 2) for v in p) for p in points[-3:]]} "
          f"({seconds:.0f} s)", flush=True)
    return {"name": name, "seed": seed, "points": points, "seconds": seconds}


def report_greedy(runs: list[dict], since: int) -> None:
    """Per seed: the final (last 3 points) of F's and the average's greedy policy, and the mean difference
    over every point from `since` on; then those paired over the seeds with a 95 % bootstrap interval."""
    rng = np.random.default_rng(0)
    for name in dict.fromkeys(run["name"] for run in runs):
        finals, spans = [], []
        for run in (run for run in runs if run["name"] == name):
            points = np.array(run["points"])
            final = points[-3:, 1:].mean(axis=0)
            later = points[points[:, 0] >= since]
            spans.append(float((later[:, 2] - later[:, 1]).mean()))
            finals.append(final)
            print(f"  {name} seed {run['seed']}: final F {final[0]:.2f}, average {final[1]:.2f}; average minus F over "
                  f"the {len(later)} points from {since}: {spans[-1]:+.2f}")
        finals = np.array(finals)
        for label, values in (("final", finals[:, 1] - finals[:, 0]), (f"points from {since}", np.array(spans))):
            draws = rng.choice(values, size=(10_000, values.size)).mean(axis=1)
            low, high = np.percentile(draws, [2.5, 97.5])
            print(f"  {name}: average minus F, {label}: {values.mean():+.2f} [{low:+.2f}, {high:+.2f}] over {values.size} seeds"
                  f" (F {finals[:, 0].mean():.2f}, average {finals[:, 1].mean():.2f})")


def bench_greedy(args: argparse.Namespace) -> None:
    configs = [parse_config(spec) for spec in args.config]
    print(f"greedy policy from F and from the average of its weights: {args.steps} env steps, seeds {args.seeds}, "
          f"evaluation every {args.eval_every} steps (10 deterministic episodes, the same candidates for both)")
    runs = training_runs(greedy_run, configs, args)
    report_greedy(runs, args.since)
    if args.out:
        Path(args.out).write_text(json.dumps(runs, indent=1))
        print(f"points written to {args.out}")


def final_return(run: dict) -> float:
    """A run's final return: the mean of its last 3 evaluations."""
    return statistics.fmean(m for _, m in run["curve"][-3:])


def paired_difference(runs: list[dict], first: str, second: str,
                      resamples: int = metrics.PAIRED_RESAMPLES) -> tuple[float, float, float, int] | None:
    """Mean over seeds of first's final return minus second's (same seed), with a 95% bootstrap CI.

    Pairing by seed removes what the two runs of one seed share (initial networks, targets), but
    only for as long as their trajectories stay close: a difference in the last bit of one update
    (another config, another precision, another CPU) grows within a few thousand steps into runs
    about 0.5 apart at 20k steps (docs/learning.md, issue 16 round 3). None with fewer than 2 paired seeds.
    """
    counts = collections.Counter((run["name"], run["seed"]) for run in runs if run["name"] in (first, second))
    if not counts or max(counts.values()) > 1:  # a seed run twice (merged configs): no pairing
        return None
    finals = [{run["seed"]: final_return(run) for run in runs if run["name"] == name} for name in (first, second)]
    difference = metrics.paired_difference(*finals, resamples=resamples)
    if difference is None or difference.interval is None:
        return None
    return difference.mean, *difference.interval, len(difference.seeds)


def unpaired_difference(runs: list[dict], first: str, second: str,
                        resamples: int = 10_000) -> tuple[float, float, float] | None:
    """first's mean final return minus second's, with a 95% bootstrap CI that resamples each config's
    runs on their own: the honest interval once same-seed runs have drifted apart. None with fewer
    than 2 runs of either."""
    finals = [np.array([final_return(run) for run in runs if run["name"] == name]) for name in (first, second)]
    if min(values.size for values in finals) < 2:
        return None
    rng = np.random.default_rng(0)
    draws = [rng.choice(values, size=(resamples, values.size)).mean(axis=1) for values in finals]
    low, high = np.percentile(draws[0] - draws[1], [2.5, 97.5])
    return float(finals[0].mean() - finals[1].mean()), float(low), float(high)


def bench_compare(args: argparse.Namespace) -> None:
    base = default_config().to_dict()  # read once: the file may change while the runs train
    configs = [parse_config(spec) for spec in (args.config or ["default:"])]
    print(f"learning comparison: {args.steps} env steps, seeds {args.seeds}, evaluation every {args.eval_every} steps "
          f"(10 deterministic episodes, dense Reacher-v5 return), {args.jobs} process(es)")
    runs = training_runs(learning_run, configs, args)
    for run in runs:
        config = next(config for name, config in configs if name == run["name"])
        run["changes"] = {key: value for key, value in config.to_dict().items() if base[key] != value and key != "seed"}
    report_runs(runs)
    if args.out:
        Path(args.out).write_text(json.dumps(runs, indent=1))
        print(f"curves written to {args.out}")


def report_runs(runs: list[dict], reference: str | None = None) -> None:
    """The comparison table of runs (one row per config name, in first-seen order) and each config's
    difference to `reference` (default: the first), paired by seed where every seed is run once."""
    names = list(dict.fromkeys(run["name"] for run in runs))
    reference = names[0] if reference is None else reference
    if reference not in names:
        raise SystemExit(f"no runs named {reference!r} (have {', '.join(names)})")
    print(f"{'config':24s} {'runs':>4s} {'final (mean last 3 evals)':>28s} {'sampled (last 20)':>18s} "
          f"{'mean over curve':>16s} {'s/run':>7s}  changes")
    for name in names:
        mine = [run for run in runs if run["name"] == name]
        finals = [final_return(run) for run in mine]
        areas = [statistics.fmean(m for _, m in run["curve"]) for run in mine]
        spread = statistics.pstdev(finals) if len(finals) > 1 else 0.0
        sampled = statistics.fmean(run["sampled_final"] for run in mine)
        print(f"{name:24s} {len(mine):4d} {statistics.fmean(finals):18.2f} +- {spread:5.2f} {sampled:18.2f} "
              f"{statistics.fmean(areas):16.2f} {statistics.fmean(run['seconds'] for run in mine):7.0f}  "
              f"{mine[0].get('changes', '')}")
    if min(sum(run["name"] == name for run in runs) for name in names) < 3:
        print("(a bootstrap interval over fewer than 3 runs only spans those runs: read it as their range, not as confidence)")
    for name in names:
        if name == reference:
            continue
        difference = paired_difference(runs, reference, name)
        if difference is not None:
            mean, low, high, count = difference
            print(f"{reference} - {name}: final return difference {mean:+.2f}, 95% bootstrap CI "
                  f"[{low:+.2f}, {high:+.2f}] over {count} paired seeds")
        unpaired = unpaired_difference(runs, reference, name)
        if unpaired is not None:
            print("{} - {}: unpaired (runs resampled per config) {:+.2f}, 95% bootstrap CI [{:+.2f}, {:+.2f}]".format(
                reference, name, *unpaired))


def bench_curves(args: argparse.Namespace) -> None:
    """report_runs over the curves of earlier compare runs (--out files), configs renamed by --merge."""
    renames = {}
    for spec in args.merge or []:
        new, _, olds = spec.partition("=")
        renames.update({old: new for old in olds.split(",")})
    runs = [run for path in args.files for run in json.loads(Path(path).read_text())]
    for run in runs:
        run["name"] = renames.get(run["name"], run["name"])
    report_runs(runs, args.reference)


# ------------------------------------------------------------------------------------ saved agents
def policy_returns(agent: WINFlowNetsAgent, episodes: int) -> tuple[float, float]:
    """(greedy, sampled) mean return on the evaluation episodes: argmax of F, and actions drawn from F."""
    greedy, _ = evaluate(make_env(seed=EVAL_SEED), agent, episodes=episodes, seed=EVAL_SEED)
    env, sampled = make_env(seed=EVAL_SEED), []
    for index in range(episodes):
        sampled.append(run_episode(env, agent, training=False, seed=EVAL_SEED + index).episode_return)
    return greedy, statistics.fmean(sampled)


def mean_sampler_entropy(agent: WINFlowNetsAgent, states: torch.Tensor) -> float:
    """The sampler's mean differential entropy (nats) on states, at the agent's beta and candidate count."""
    generator = torch.Generator().manual_seed(0)
    with matmul_precision(agent.precision):
        return float(sampler_entropy(agent.flow, states, agent.action_dim, agent.config.candidate_actions,
                                     agent.sampling_scale, generator).mean())


def bench_agents(args: argparse.Namespace) -> None:
    candidates = f", {args.candidates} candidates per action" if args.candidates else ""
    candidates += f", greedy refined by {args.refine} more around the argmax" if args.refine is not None else ""
    print(f"saved agents on the {args.episodes} evaluation episodes (reset seeds {EVAL_SEED}...){candidates}: "
          "greedy (argmax of F) and sampled (actions drawn from F, as in training); the sampler's "
          f"differential entropy on 200 greedy states (uniform: {ACTION_DIM * math.log(2.0):.2f} nats; SAC's "
          f"target: {-ACTION_DIM})")
    results = []
    for path in args.paths:
        agent = WINFlowNetsAgent.load(path)
        if args.candidates:
            agent.config = agent.config.replace(candidate_actions=args.candidates)
        if args.refine is not None:
            agent.config = agent.config.replace(greedy_refine_actions=args.refine)
        greedy, sampled = policy_returns(agent, args.episodes)
        entropy = mean_sampler_entropy(agent, greedy_states(agent, 200))
        results.append((greedy, sampled, entropy))
        print(f"  {path}: {agent.env_steps} env steps, phase {agent.phase}, flow_beta {agent.flow_beta:.1f}: "
              f"greedy {greedy:.2f}, sampled {sampled:.2f}, entropy {entropy:.2f}")
    if len(results) > 1:
        means = [statistics.fmean(column) for column in zip(*results)]
        print(f"  mean over {len(results)}: greedy {means[0]:.2f}, sampled {means[1]:.2f}, entropy {means[2]:.2f}")


def main() -> None:
    torch.set_num_threads(1)
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    commands = parser.add_subparsers(dest="command", required=True)
    throughput = commands.add_parser("throughput")
    latency = commands.add_parser("latency")
    memory = commands.add_parser("memory")
    every = commands.add_parser("all")
    for sub in (throughput, every):
        sub.add_argument("--warmup-steps", type=int, default=1000)
        sub.add_argument("--dual-steps", type=int, default=3000)
        sub.add_argument("--sac-steps", type=int, default=3000)
        sub.add_argument("--rounds", type=int, default=6, help="stretches per learner, taken in turn")
        sub.add_argument("--config", action="append",
                         help="name:field=value,...: also the dual rate of that config (throughput)")
    for sub in (latency, every):
        sub.add_argument("--calls", type=int, default=5000)
    for sub in (memory, every):
        sub.add_argument("--transitions", type=int, default=1_000_000)
        sub.add_argument("--episodes", type=int, default=5)
        sub.add_argument("--save-to", default=None, help="also save a checkpoint there and report the RSS after it")
    child = commands.add_parser("memory-child")
    child.add_argument("--transitions", type=int, required=True)
    child.add_argument("--episodes", type=int, required=True)
    child.add_argument("--save-to", default=None)
    loader = commands.add_parser("load-child")
    loader.add_argument("path")
    loader.add_argument("--episodes", type=int, required=True)
    compare = commands.add_parser("compare")
    compare.add_argument("--steps", type=int, default=20_000)
    compare.add_argument("--eval-every", type=int, default=2_000)
    compare.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    compare.add_argument("--config", action="append", help="name:field=value,... (changes to config/winflownets.yaml)")
    compare.add_argument("--jobs", type=int, default=1)
    compare.add_argument("--out", default=None, help="write every curve as JSON")
    greedy = commands.add_parser("greedy")
    greedy.add_argument("--steps", type=int, default=100_000)
    greedy.add_argument("--eval-every", type=int, default=2_500)
    greedy.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    greedy.add_argument("--config", action="append", required=True,
                        help="name:field=value,... with greedy_average_rate (changes to config/winflownets.yaml)")
    greedy.add_argument("--since", type=int, default=50_000, help="the mean difference over the points from this step on")
    greedy.add_argument("--jobs", type=int, default=1)
    greedy.add_argument("--out", default=None, help="write every run's points as JSON")
    agents = commands.add_parser("agents")
    agents.add_argument("paths", nargs="+", help="agent checkpoints (e.g. a benchmark run's agent-final.ckpt)")
    agents.add_argument("--episodes", type=int, default=20)
    agents.add_argument("--candidates", type=int, default=None, help="M candidates per action (default: the agent's)")
    agents.add_argument("--refine", type=int, default=None,
                        help="greedy_refine_actions for the greedy episodes (default: the agent's)")
    precision = commands.add_parser("precision")
    precision.add_argument("paths", nargs="*", help="agent checkpoints (default: a fresh agent)")
    precision.add_argument("--states", type=int, default=200)
    outflow = commands.add_parser("outflow")
    outflow.add_argument("paths", nargs="+", help="agent checkpoints in the dual phase")
    outflow.add_argument("--states", type=int, default=256)
    curves = commands.add_parser("curves")
    curves.add_argument("files", nargs="+", help="compare --out files")
    curves.add_argument("--reference", default=None, help="the config the others are compared with (default: the first)")
    curves.add_argument("--merge", action="append", help="NEW=OLD1,OLD2: count those configs' runs as one config")
    args = parser.parse_args()
    if args.command == "curves":
        bench_curves(args)
    elif args.command == "agents":
        bench_agents(args)
    elif args.command == "precision":
        bench_precision(args)
    elif args.command == "outflow":
        bench_outflow(args)
    elif args.command == "memory-child":
        memory_child(args.transitions, args.episodes, args.save_to)
    elif args.command == "load-child":
        load_child(args.path, args.episodes)
    elif args.command == "compare":
        bench_compare(args)
    elif args.command == "greedy":
        bench_greedy(args)
    else:
        if args.command in ("throughput", "all"):
            bench_throughput(args)
        if args.command in ("latency", "all"):
            bench_latency(args)
        if args.command in ("memory", "all"):
            bench_memory(args)


if __name__ == "__main__":
    main()
