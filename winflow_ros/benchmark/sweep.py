"""A sweep: methods x conditions x seeds, run in parallel on local cores or as Ray tasks, resumable.

Each run executes in a worker process (local: a spawn-context process pool; Ray: one task with
num_cpus=1), with one torch thread, and returns its raw result; this driver process adds the metrics
and writes the files, so both back ends produce the same files from the same runs. Fault runs of one
method and seed share their normal phase: they go to one worker as a chain (runs.execute_chain),
which trains that phase once.

Resuming: a run whose summary is valid and made for the same spec is skipped; a run with a missing
or damaged summary is redone, from its own checkpoint when it has one (runs.execute_run). A summary
made for another spec (say, another --steps into the same folder) stops the sweep before anything
runs, rather than being silently mixed with the new runs or overwritten.
"""
from __future__ import annotations

import concurrent.futures
import multiprocessing
import os
import re
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from winflow_ros.analysis import metrics
from winflow_ros.benchmark.results import ResultStore, build_summary
from winflow_ros.benchmark.runs import execute_chain
from winflow_ros.benchmark.spec import RunSpec
from winflow_common.processes import die_with_parent
from winflow_common.progress import Progress, duration

REDRAW_S = 1.0  # s between two redraws of the sweep's progress bar on a terminal (its elapsed time and ETA)

# Rough training cost per env step on one core of the 2-core development machine (ms), only to
# start the longest runs first, so that the pool does not end with one long run on one core.
_MS_PER_STEP = {
    "sac": 25.0, "sac_reaction": 25.0, "ddpg": 20.0, "ppo": 1.0,
    "winflownets": 10.0, "winflownets_v1": 10.0, "winflownets_v2": 10.0, "cflownets": 5.0,
}
_RAY_ADDRESS = re.compile(r"^(auto|ray://[^\s:/]+:\d{1,5}|[^\s:/]+:\d{1,5})$")


class SweepError(RuntimeError):
    """The sweep cannot start (the message says why); nothing has been run or changed."""


@dataclass
class SweepOutcome:
    """What happened to each requested run."""

    skipped: list[str] = field(default_factory=list)
    completed: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)


def validate_ray_address(address: str) -> str:
    """host:port, ray://host:port or auto; ValueError otherwise."""
    if not _RAY_ADDRESS.match(address):
        raise ValueError(f"--ray-address must be host:port, ray://host:port or auto, got {address!r}")
    return address


def _spec_difference(stored: dict[str, Any], wanted: dict[str, Any]) -> str:
    keys = sorted(key for key in set(stored) | set(wanted) if stored.get(key) != wanted.get(key))
    return ", ".join(f"{key}: {stored.get(key)!r} there, {wanted.get(key)!r} asked" for key in keys)


def pending_runs(specs: Sequence[RunSpec], store: ResultStore, log: Callable[[str], None]) -> tuple[list[RunSpec], list[str]]:
    """(runs still to do, run ids already complete). SweepError if a stored run has another spec."""
    todo, done, conflicts = [], [], []
    for spec in specs:
        json_path = store.json_path(spec.run_id)
        try:
            stored = store.read_run(spec.run_id)
        except ValueError as error:
            if json_path.exists():
                log(f"[sweep] redoing {spec.run_id}: {error}")
            todo.append(spec)
            continue
        if not spec.matches(stored.summary.get("spec")):
            conflicts.append(f"{json_path}: {_spec_difference(stored.summary.get('spec') or {}, spec.to_dict())}")
        else:
            done.append(spec.run_id)
    if conflicts:
        raise SweepError(
            "these completed runs were made with other settings; use another --out or delete them:\n  "
            + "\n  ".join(conflicts)
        )
    return todo, done


def _local_executor(workers: int) -> concurrent.futures.Executor:
    """Spawned workers that die with this process: a killed sweep leaves no run training on (and
    checkpointing into its folder) as an orphan; the next sweep resumes from the checkpoints."""
    return concurrent.futures.ProcessPoolExecutor(
        max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
        initializer=die_with_parent, initargs=(os.getpid(),))


class _RayExecutor:
    """Submits runs as Ray tasks (one CPU each) on the cluster at `address`; futures as concurrent.futures."""

    def __init__(self, address: str) -> None:
        # One progress line per evaluation: Ray's default de-duplication would fold lines of different runs.
        os.environ.setdefault("RAY_DEDUP_LOGS", "0")
        import ray  # only a Ray sweep needs it

        import sim_bridge
        import winflow_common
        import winflow_ros

        # Ship this checkout's packages to the workers, so the cluster runs the same code as this driver.
        modules = [str(Path(package.__file__).resolve().parent) for package in (winflow_common, sim_bridge, winflow_ros)]
        ray.init(
            address=address,
            runtime_env={"py_modules": modules, "excludes": ["__pycache__", "*.pyc"]},
            log_to_driver=True,
        )
        self._ray = ray
        self._tasks: dict[Callable[..., Any], Any] = {}
        self._refs: list[Any] = []

    def submit(self, function: Callable[..., Any], *args: Any) -> concurrent.futures.Future:
        if function not in self._tasks:
            self._tasks[function] = self._ray.remote(num_cpus=1, max_retries=0)(function)
        ref = self._tasks[function].remote(*args)
        self._refs.append(ref)
        return ref.future()

    def shutdown(self, wait: bool = True, cancel_futures: bool = False) -> None:
        if cancel_futures:
            for ref in self._refs:
                self._ray.cancel(ref, force=True)
        self._ray.shutdown()


def _chains(specs: Sequence[RunSpec]) -> list[list[RunSpec]]:
    """Fault runs grouped by their normal phase (one chain each), normal runs alone; longest first (LPT)."""
    groups: dict[str, list[RunSpec]] = {}
    for spec in specs:
        key = spec.run_id if spec.condition == "normal" else spec.normal_phase_key
        groups.setdefault(key, []).append(spec)

    def cost(chain: list[RunSpec]) -> float:
        steps = chain[0].normal_steps + sum(spec.fault_steps for spec in chain)
        return steps * _MS_PER_STEP[chain[0].method]

    return sorted(groups.values(), key=lambda chain: -cost(chain))


def run_sweep(
    specs: Sequence[RunSpec],
    store: ResultStore,
    workers: int,
    ray_address: str | None,
    checkpoint_interval_s: float,
    settings: metrics.SampleEfficiencySettings,
    log: Callable[[str], None],
    tensorboard: bool = False,
) -> SweepOutcome:
    """Run every spec not yet complete; write each run's CSV + JSON as it finishes.

    A progress bar (plain lines when stdout is not a terminal) counts the runs done of those to do,
    with their rate and the ETA of the whole sweep at that rate. With tensorboard, each run writes
    its scalars into store.tensorboard_dir(run_id) as it goes.
    """
    ids = [spec.run_id for spec in specs]
    if len(set(ids)) != len(ids):
        raise SweepError("the sweep lists a run twice")
    todo, done = pending_runs(specs, store, log)
    outcome = SweepOutcome(skipped=done)
    for run_id in done:
        log(f"[sweep] skipping {run_id}: already complete")
    if not todo:
        log(f"[sweep] all {len(specs)} runs are complete")
        return outcome
    chains = _chains(todo)
    where = f"Ray cluster {ray_address}" if ray_address else f"{min(workers, len(chains))} local worker process(es)"
    shared = sum(len(chain) - 1 for chain in chains)
    log(
        f"[sweep] {len(todo)} run(s) to do, {len(done)} already complete; running on {where}"
        + (f"; {shared} run(s) start from another run's normal phase" if shared else "")
    )
    if tensorboard:
        log(f"[sweep] TensorBoard scalars of each run: tensorboard --logdir {store.tensorboard_root}")
    executor = _RayExecutor(ray_address) if ray_address else _local_executor(min(workers, len(chains)))
    started = time.perf_counter()
    bar = Progress("sweep")
    try:
        futures = {
            executor.submit(
                execute_chain,
                [spec.to_dict() for spec in chain],
                [str(store.checkpoint_dir(spec.run_id)) for spec in chain],
                checkpoint_interval_s,
                None,
                [str(store.tensorboard_dir(spec.run_id)) if tensorboard else None for spec in chain],
            ): chain
            for chain in chains
        }
        pending = set(futures)
        while pending:
            finished, pending = concurrent.futures.wait(
                pending, timeout=REDRAW_S if bar.terminal else None, return_when=concurrent.futures.FIRST_COMPLETED
            )
            for future in finished:
                _collect(future, futures[future], store, settings, outcome, len(todo), started, _above(bar, log))
            done = len(outcome.completed) + len(outcome.failed)
            if finished or bar.terminal:  # plain: one line per finished chain
                bar.show(sweep_line(done, len(todo), time.perf_counter() - started, len(outcome.failed)),
                         done / len(todo))
        if bar.terminal:
            bar.stream.write("\n")
    except KeyboardInterrupt:
        if bar.terminal:
            bar.stream.write("\n")
        executor.shutdown(wait=False, cancel_futures=True)
        log("[sweep] interrupted; run the same command again to resume")
        raise
    executor.shutdown(wait=True)
    return outcome


def sweep_line(done: int, total: int, elapsed_s: float, failed: int = 0) -> str:
    """`[sweep] 2/6 runs done | 3.1 runs/h | eta 1 h 17 min for the whole sweep (...)`.

    Rate and ETA count whole runs at the rate so far: the longest runs start first (LPT), so the
    first to finish are long ones and the ETA errs long."""
    line = f"[sweep] {done}/{total} runs done" + (f" ({failed} failed)" if failed else "")
    if done == 0 or elapsed_s <= 0:
        return f"{line} | {duration(elapsed_s)} elapsed, no run finished yet (no ETA)"
    per_s = done / elapsed_s
    rate = (f"{per_s:.2f} runs/s" if per_s >= 1 else f"{per_s * 60:.2f} runs/min" if per_s * 60 >= 1
            else f"{per_s * 3600:.2f} runs/h")
    if done >= total:
        return f"{line} | {rate} | {duration(elapsed_s)} for the whole sweep"
    return (f"{line} | {rate} | eta {duration((total - done) / per_s)} for the whole sweep "
            f"(at the rate so far; {duration(elapsed_s)} elapsed)")


def _above(bar: Progress, log: Callable[[str], None]) -> Callable[[str], None]:
    """log, on a terminal after erasing the bar's line (the next update redraws it below)."""
    if not bar.terminal:
        return log

    def above(line: str) -> None:
        bar.stream.write("\r\033[K")
        log(line)

    return above


def _collect(
    future: concurrent.futures.Future,
    chain: list[RunSpec],
    store: ResultStore,
    settings: metrics.SampleEfficiencySettings,
    outcome: SweepOutcome,
    total: int,
    started: float,
    log: Callable[[str], None],
) -> None:
    """Write the finished chain's runs (or record its failure) and log one line per run."""
    try:
        results = future.result()
    except Exception as error:  # noqa: BLE001 - one failed chain must not stop the others
        for spec in chain:
            outcome.failed[spec.run_id] = f"{type(error).__name__}: {error}"
            log(f"[sweep] FAILED {spec.run_id}: {type(error).__name__}: {error}")
        return
    for spec, result in zip(chain, results, strict=True):
        summary = build_summary(result, settings)
        store.write_run(summary, result["records"])
        outcome.completed.append(spec.run_id)
        run_metrics = summary["metrics"]
        efficiency = run_metrics["sample_efficiency_steps"]
        finished = len(outcome.completed) + len(outcome.failed)
        log(
            f"[sweep] done {finished}/{total} {spec.run_id}: final {run_metrics['final_mean']:.2f}"
            f" ± {run_metrics['final_std']:.2f}, sample efficiency "
            f"{'not stabilised' if efficiency is None else f'{efficiency} steps'},"
            f" {summary['timing']['env_steps_per_s']:.0f} env steps/s;"
            f" sweep elapsed {time.perf_counter() - started:.0f}s"
        )
