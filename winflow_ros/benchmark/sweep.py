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

from winflow_ros.benchmark import metrics
from winflow_ros.benchmark.results import ResultStore, build_summary
from winflow_ros.benchmark.runs import execute_chain
from winflow_ros.benchmark.spec import RunSpec

# Rough training cost per env step on one core of the 2-core development machine (ms), only to
# start the longest runs first, so that the pool does not end with one long run on one core.
_MS_PER_STEP = {
    "sac": 25.0, "ddpg": 20.0, "ppo": 1.0,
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
        if stored.summary.get("spec") != spec.to_dict():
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
    return concurrent.futures.ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"))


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
) -> SweepOutcome:
    """Run every spec not yet complete; write each run's CSV + JSON as it finishes."""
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
    executor = _RayExecutor(ray_address) if ray_address else _local_executor(min(workers, len(chains)))
    started = time.perf_counter()
    try:
        futures = {
            executor.submit(
                execute_chain,
                [spec.to_dict() for spec in chain],
                [str(store.checkpoint_dir(spec.run_id)) for spec in chain],
                checkpoint_interval_s,
            ): chain
            for chain in chains
        }
        for future in concurrent.futures.as_completed(futures):
            chain = futures[future]
            try:
                results = future.result()
            except Exception as error:  # noqa: BLE001 - one failed chain must not stop the others
                for spec in chain:
                    outcome.failed[spec.run_id] = f"{type(error).__name__}: {error}"
                    log(f"[sweep] FAILED {spec.run_id}: {type(error).__name__}: {error}")
                continue
            for spec, result in zip(chain, results, strict=True):
                summary = build_summary(result, settings)
                store.write_run(summary, result["records"])
                outcome.completed.append(spec.run_id)
                run_metrics = summary["metrics"]
                efficiency = run_metrics["sample_efficiency_steps"]
                finished = len(outcome.completed) + len(outcome.failed)
                log(
                    f"[sweep] done {finished}/{len(todo)} {spec.run_id}: final {run_metrics['final_mean']:.2f}"
                    f" ± {run_metrics['final_std']:.2f}, sample efficiency "
                    f"{'not stabilised' if efficiency is None else f'{efficiency} steps'},"
                    f" {summary['timing']['env_steps_per_s']:.0f} env steps/s;"
                    f" sweep elapsed {time.perf_counter() - started:.0f}s"
                )
    except KeyboardInterrupt:
        executor.shutdown(wait=False, cancel_futures=True)
        log("[sweep] interrupted; run the same command again to resume")
        raise
    executor.shutdown(wait=True)
    return outcome
