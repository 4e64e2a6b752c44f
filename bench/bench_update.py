"""Where a dual-phase update's time goes, and what F's pass without autograd saves (one CPU thread).

Run from the repository root:
  .venv/bin/python bench/bench_update.py profile [--steps 500] [--top 25]
  .venv/bin/python bench/bench_update.py forward [--calls 100] [--rounds 5]

profile: the default agent past a warm-up of 1000 steps, its next --steps env steps (acting and every
update) under torch.profiler: the operators with the most CPU time of their own, and each one's share.
forward: F at the default size with fresh weights moved off their initial values, at the shapes its
no-grad calls take (the outflow's 256 states x 33 child actions, acting's M candidates, G's parents'
size of 1024 rows), against the plain nn.Module pass under no_grad (nn.LayerNorm's native kernel, new
tensors throughout) in interleaved rounds: the time of each, their ratio, the page faults per call and the
largest difference. A fresh process with a small heap maps every 4 MiB tensor afresh and faults its pages
in (which a trainer's grown heap does not: its dual phase counts well under one page fault per env step),
so on glibc this keeps freed memory in the heap first (mallopt), as a trainer's heap has it.
docs/benchmarks.md, "The update's time", has the figures.
"""
from __future__ import annotations

import argparse
import ctypes
import resource
import sys
import time
from collections.abc import Callable
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_learning import STATE_DIM, ACTION_DIM, default_config, flow_stepper  # noqa: E402
from winflow_ros.flownets import networks  # noqa: E402
from winflow_ros.flownets.networks import FlowNetwork, matmul_precision  # noqa: E402


def bench_profile(args: argparse.Namespace) -> None:
    from torch.profiler import ProfilerActivity, profile

    advance = flow_stepper(default_config(), seed=0, warmup=1000)
    advance(100)  # past the first dual episodes' one-off allocations
    with profile(activities=[ProfilerActivity.CPU]) as profiler:
        started = time.perf_counter()
        steps = advance(args.steps)
        wall = time.perf_counter() - started
    events = profiler.key_averages()
    total = sum(event.self_cpu_time_total for event in events)
    print(f"{steps} dual-phase env steps under the profiler: {steps / wall:.1f} env steps/s (the profiler slows them)")
    print(f"{'operator':48s} {'self CPU ms':>11s} {'share':>6s} {'calls':>7s} {'us/call':>8s}")
    for event in sorted(events, key=lambda event: -event.self_cpu_time_total)[:args.top]:
        print(f"{event.key[:48]:48s} {event.self_cpu_time_total / 1e3:11.1f} {event.self_cpu_time_total / total:6.1%} "
              f"{event.count:7d} {event.self_cpu_time_total / event.count:8.1f}")


def plain_pass(flow: FlowNetwork, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """F's layers as nn.Module calls: the pass autograd's path takes, here without autograd."""
    return flow.body(flow.action_in(action) + flow.state_in(state)).squeeze(-1)


def keep_freed_memory() -> bool:
    """glibc only: large blocks from the heap, and freed memory kept there (M_MMAP_THRESHOLD, M_TRIM_THRESHOLD)."""
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return False
    return bool(libc.mallopt(-3, 1 << 30) and libc.mallopt(-1, (1 << 31) - 1))


def unsliced(flow: FlowNetwork, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """F's pass without autograd in one slice, whatever the rows (what the slices add)."""
    rows_per_pass, networks.ROWS_PER_PASS = networks.ROWS_PER_PASS, 1 << 62
    try:
        return flow(state, action)
    finally:
        networks.ROWS_PER_PASS = rows_per_pass


def timed(function: Callable[[], torch.Tensor], calls: int) -> tuple[float, float]:
    """CPU seconds (of this thread: robust to other processes on the cores) and page faults per call."""
    faults, started = resource.getrusage(resource.RUSAGE_SELF).ru_minflt, time.thread_time()
    for _ in range(calls):
        function()
    return (time.thread_time() - started) / calls, (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults) / calls


def bench_forward(args: argparse.Namespace) -> None:
    kept = keep_freed_memory()
    config = default_config()
    torch.manual_seed(0)
    flow = FlowNetwork(STATE_DIM, ACTION_DIM, config.flow_hidden, config.flow_layers, config.flow_layer_norm)
    flow.requires_grad_(False)
    for parameter in flow.parameters():  # a LayerNorm's weights and bias away from 1 and 0, as after training
        parameter.add_(torch.randn_like(parameter) * 0.3)
    shapes = {
        f"outflow (256 states x {config.outflow_actions + 1} child actions)":
            ((256, 1, 1, STATE_DIM), (256, 1, config.outflow_actions + 1, ACTION_DIM)),
        f"acting (one state, M = {config.candidate_actions})": ((1, STATE_DIM), (config.candidate_actions, ACTION_DIM)),
        "1024 rows, one action per state": ((1024, STATE_DIM), (1024, ACTION_DIM)),
    }
    print(f"F {config.flow_layers}x{config.flow_hidden}, LayerNorm {config.flow_layer_norm}, matmul_precision "
          f"{config.matmul_precision}; {args.rounds} rounds of {args.calls} calls each, in turn (CPU ms per call); "
          f"freed memory kept in the heap: {'yes' if kept else 'no (not glibc)'}")
    with torch.no_grad(), matmul_precision(config.matmul_precision):
        for label, (state_shape, action_shape) in shapes.items():
            state, action = torch.randn(state_shape), torch.rand(action_shape) * 2.0 - 1.0
            difference = float((flow(state, action) - plain_pass(flow, state, action)).abs().max())
            passes = {"nn.Module pass": lambda: plain_pass(flow, state, action),
                      "F's pass in one slice": lambda: unsliced(flow, state, action),
                      "F's pass": lambda: flow(state, action)}
            sums = {name: [0.0, 0.0] for name in passes}
            for _ in range(args.rounds):
                for name, function in passes.items():
                    sums[name] = [total + part for total, part in zip(sums[name], timed(function, args.calls))]
            plain = sums["nn.Module pass"][0]
            print(f"  {label}: largest difference {difference:.1e}")
            for name, (seconds, faults) in sums.items():
                print(f"    {name:22s} {seconds / args.rounds * 1e3:7.3f} ms, {seconds / plain:.2f} of the nn.Module pass, "
                      f"{faults / args.rounds:.1f} page faults per call")


def main() -> None:
    torch.set_num_threads(1)
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    commands = parser.add_subparsers(dest="command", required=True)
    profiled = commands.add_parser("profile")
    profiled.add_argument("--steps", type=int, default=500)
    profiled.add_argument("--top", type=int, default=25)
    forward = commands.add_parser("forward")
    forward.add_argument("--calls", type=int, default=100)
    forward.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args()
    bench_profile(args) if args.command == "profile" else bench_forward(args)


if __name__ == "__main__":
    main()
