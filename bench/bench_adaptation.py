"""Probes of fault detection and reaction: one normal phase per seed, then every reaction config under every fault.

Run from the repository root:
  .venv/bin/python bench/bench_adaptation.py --seeds 0 1 --normal-steps 15000 --fault-steps 10000 \
      --config off:reaction=false --config react: --repair-steps 3000 --jobs 2 --out /tmp/adapt.json

Each seed trains the default config (config/winflownets.yaml, with the changes of --normal-config) on the
intact arm for --normal-steps (once, cached in --cache, evaluated on the intact arm every --eval-every
steps), then each --config (changes of runtime fields, applied at the switch) keeps
training that agent under each fault for --fault-steps, evaluated on the benchmark's 10 evaluation
episodes under the fault every --eval-every steps, and with --repair-steps the fault is then set back
to none. Printed: final return (mean of the last 3 evaluations), the detections with their delay from
the switch (and from the repair) with the share of transitions the first one found changed, the mean of
every evaluation after the switch and the mean change from one evaluation to the next (its swing), false
alarms of the normal phase, paired differences against the
first config with a 95 % bootstrap CI, and zero torque and a fresh SB3 SAC (--sac) under each fault
on the same evaluation episodes. --sac-transfer: SAC trained on the intact arm first; --sac-reaction
RUNS.json: that SAC replaying the flows' reaction at the detections of a saved flow run (issue 18's
honesty row). --faults none keeps training on the intact arm. docs/learning.md ("Adapting to faults",
"The discount") has the commands and figures.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import multiprocessing
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench_learning import default_config, paired_difference, parse_changes, parse_config  # noqa: E402
from winflow_ros.env import task  # noqa: E402
from winflow_ros.analysis import metrics  # noqa: E402
from winflow_ros.benchmark.report import reference_levels  # noqa: E402
from winflow_ros.benchmark.results import commit_file  # noqa: E402
from winflow_ros.benchmark.spec import CONDITION_FAULTS, DEFAULT_EVAL_SEED, ReplayReaction, derived_seed  # noqa: E402
from winflow_ros.flownets import WINFlowNetsAgent, WINFlowNetsConfig  # noqa: E402
from winflow_ros.flownets.checkpoint import read_checkpoint  # noqa: E402
from winflow_ros.flownets.trainer import evaluate, run_episode  # noqa: E402
from winflow_ros.env.gym_env import make_env  # noqa: E402
from winflow_common.atomic_file import atomic_write_bytes  # noqa: E402

EVAL_EPISODES = 10
SAC_REACTION = "SAC + the flows' reaction"


def normal_phase_path(cache: str, seed: int, steps: int, normal_changes: dict[str, Any]) -> Path:
    """Where a seed's normal-phase agent is cached: its --normal-config changes are part of the name, so a
    cache folder can hold phases of several base configs and never hands one out for another."""
    suffix = "".join(f"_{key}={value}" for key, value in sorted(normal_changes.items()))
    return Path(cache) / f"normal_s{seed}_{steps}{suffix}.ckpt"


# Fields of config/winflownets.yaml's fault section: detection and reaction, which change nothing in a phase without a detection.
FAULT_FIELDS = frozenset(field.name for field in dataclasses.fields(WINFlowNetsConfig)
                         if field.metadata["section"].startswith("fault detection"))


def cached_config_differences(state: dict[str, Any], wanted: dict[str, Any]) -> dict[str, tuple[Any, Any]]:
    """{field: (cached, wanted)} where a cached normal-phase agent (its checkpoint's state) was trained with another
    config than asked for; the fault section's fields count only where the phase had a detection (else they did
    nothing in it)."""
    cached = state["config"]
    ignored = FAULT_FIELDS if not state["monitor"]["detections"] else frozenset()
    return {key: (cached.get(key), value) for key, value in wanted.items()
            if key not in ignored and cached.get(key) != value}


def check_cached_normal_phases(base: dict[str, Any], normal_changes: dict[str, Any], args: argparse.Namespace) -> None:
    """Refuse a cached normal phase trained with other settings (e.g. one cached before the default changed).
    Only the checkpoint's state is read: no agent is built and the process's random streams stay as they are."""
    for seed in args.seeds:
        path = normal_phase_path(args.cache, seed, args.normal_steps, normal_changes)
        if path.exists() and (differences := cached_config_differences(read_checkpoint(path), {**base, "seed": seed})):
            raise SystemExit(f"{path} was trained with other settings than asked for ({{field: (cached, asked)}}: "
                             f"{differences}): use another --cache or --normal-config")


def normal_phase(job: tuple[dict[str, Any], dict[str, Any], int, int, int, str]) -> dict[str, Any]:
    """Train the base agent of one seed on the intact arm and save it with its learning curve (reused when saved).

    The curve is a sidecar JSON; phases cached before it was recorded have none (curve None)."""
    base, normal_changes, seed, steps, eval_every, cache = job
    torch.set_num_threads(1)
    path = normal_phase_path(cache, seed, steps, normal_changes)
    curve_path = path.with_suffix(".json")
    if path.exists():
        agent = WINFlowNetsAgent.load(path)
        curve = json.loads(curve_path.read_text())["curve"] if curve_path.exists() else None
        return {"seed": seed, "path": str(path), "false_alarms": len(agent.detections), "seconds": 0.0, "curve": curve}
    started = time.perf_counter()
    agent = WINFlowNetsAgent(WINFlowNetsConfig.from_dict({**base, "seed": seed}), task.OBSERVATION_SIZE, task.ACTION_SIZE)
    env, eval_env, curve, next_eval = make_env(seed=seed), make_env(), [], eval_every
    while agent.env_steps < steps:
        run_episode(env, agent)  # evaluation draws from a stream of its own: the training run is the same without it
        if agent.env_steps >= next_eval:
            curve.append((agent.env_steps, evaluate(eval_env, agent, EVAL_EPISODES, DEFAULT_EVAL_SEED)[0]))
            next_eval += eval_every
    path.parent.mkdir(parents=True, exist_ok=True)
    agent.save(path)  # atomic, as the curve: a killed run leaves the whole file or none
    atomic_write_bytes(curve_path, json.dumps({"curve": curve}).encode())
    seconds = time.perf_counter() - started
    print(f"  normal phase seed {seed}: {agent.env_steps} steps, evals {[round(m, 2) for _, m in curve[-3:]]}, "
          f"{len(agent.detections)} detection(s) ({seconds:.0f} s)", flush=True)
    return {"seed": seed, "path": str(path), "false_alarms": len(agent.detections), "seconds": seconds, "curve": curve}


def fault_phase(job: tuple[str, dict[str, Any], int, str, str, int, int, int]) -> dict[str, Any]:
    """One config under one fault from a seed's normal-phase agent: evaluations, detections, sampled returns."""
    name, values, seed, fault, path, fault_steps, repair_steps, eval_every = job
    torch.set_num_threads(1)
    agent = WINFlowNetsAgent.load(path)
    agent.config = WINFlowNetsConfig.from_dict({**values, "seed": seed})  # only runtime fields may differ from the saved
    switch = agent.env_steps
    env, eval_env = make_env(fault=fault, seed=derived_seed(seed, switch)), make_env(fault=fault)
    started, curve, sampled = time.perf_counter(), [], []
    curve.append((0, evaluate(eval_env, agent, EVAL_EPISODES, DEFAULT_EVAL_SEED)[0]))
    next_eval = switch + eval_every
    while agent.env_steps < switch + fault_steps:
        sampled.append(run_episode(env, agent).episode_return)
        if agent.env_steps >= next_eval:
            curve.append((agent.env_steps - switch, evaluate(eval_env, agent, EVAL_EPISODES, DEFAULT_EVAL_SEED)[0]))
            next_eval += eval_every
    repair = agent.env_steps
    env.set_fault("none")
    while agent.env_steps < repair + repair_steps:
        run_episode(env, agent)
    detections = [dict(record, after_switch=record["env_step"] - switch, after_repair=record["env_step"] - repair)
                  for record in agent.detections if record["env_step"] > switch]
    seconds = time.perf_counter() - started
    print(f"  {name} {fault} seed {seed}: evals {[round(m, 2) for _, m in curve[-3:]]}, detections "
          f"{[(d['kind'], d['env_step'] - switch) for d in detections]} ({seconds:.0f} s)", flush=True)
    return {"name": name, "fault": fault, "seed": seed, "curve": curve, "sampled_final": statistics.fmean(sampled[-20:]),
            "detections": detections, "repair_step": repair - switch, "seconds": seconds}


def fresh_flow(job: tuple[dict[str, Any], int, str, int, int]) -> dict[str, Any]:
    """The default WINFlowNets trained from scratch under the fault (warm-up included), evaluated like the others."""
    base, seed, fault, steps, eval_every = job
    torch.set_num_threads(1)
    agent = WINFlowNetsAgent(WINFlowNetsConfig.from_dict({**base, "seed": seed}), task.OBSERVATION_SIZE, task.ACTION_SIZE)
    env, eval_env, curve = make_env(fault=fault, seed=seed), make_env(fault=fault), []
    while agent.env_steps < steps:
        run_episode(env, agent)
        if agent.env_steps % eval_every == 0:
            curve.append((agent.env_steps, evaluate(eval_env, agent, EVAL_EPISODES, DEFAULT_EVAL_SEED)[0]))
    print(f"  fresh WINFlowNets {fault} seed {seed}: evals {[round(m, 2) for _, m in curve[-3:]]}", flush=True)
    return {"name": "fresh WINFlowNets", "fault": fault, "seed": seed, "curve": curve}


def fresh_sac(job: tuple[int, str, int, int]) -> dict[str, Any]:
    """SB3 SAC (defaults) trained from scratch under the fault, evaluated like the flow runs."""
    from stable_baselines3 import SAC

    from winflow_ros.benchmark.learners import SB3Policy

    seed, fault, steps, eval_every = job
    torch.set_num_threads(1)
    model = SAC("MlpPolicy", make_env(fault=fault, seed=seed), seed=seed, device="cpu", buffer_size=steps)
    eval_env, curve = make_env(fault=fault), []
    for done in range(eval_every, steps + 1, eval_every):
        model.learn(total_timesteps=eval_every, reset_num_timesteps=False)
        curve.append((done, evaluate(eval_env, SB3Policy(model), EVAL_EPISODES, DEFAULT_EVAL_SEED)[0]))
    print(f"  fresh SAC {fault} seed {seed}: evals {[round(m, 2) for _, m in curve[-3:]]}", flush=True)
    return {"name": "fresh SAC", "fault": fault, "seed": seed, "curve": curve}


def sac_normal_phase(job: tuple[int, int, str]) -> dict[str, Any]:
    """SB3 SAC (defaults) on the intact arm, saved with its replay buffer (reused when already saved)."""
    from stable_baselines3 import SAC

    seed, steps, cache = job
    torch.set_num_threads(1)
    path = Path(cache) / f"sac_normal_s{seed}_{steps}"
    if not (path / "replay.pkl").exists():
        # room for a fault phase of up to twice the normal phase: a reacting buffer must never fill
        model = SAC("MlpPolicy", make_env(seed=seed), seed=seed, device="cpu", buffer_size=3 * steps + 1)
        model.learn(total_timesteps=steps)
        # Each file under a temporary name, then moved into place, the buffer last: where replay.pkl is, both are
        # whole (a kill left a torn cache before), as SB3Learner.save writes a benchmark run's checkpoint.
        path.mkdir(parents=True, exist_ok=True)
        model.save(path / ".model.tmp.zip")
        commit_file(path / ".model.tmp.zip", path / "model.zip")
        model.save_replay_buffer(path / ".replay.tmp.pkl")
        commit_file(path / ".replay.tmp.pkl", path / "replay.pkl")
        print(f"  SAC normal phase seed {seed}: {steps} steps", flush=True)
    return {"seed": seed, "path": str(path)}


def sac_fault_phase(job: tuple[int, str, str, int, int, ReplayReaction | None]) -> dict[str, Any]:
    """A seed's SAC from the end of its normal phase (networks and replay buffer) kept training under the fault;
    with a reaction, the flows' reaction replayed at a flow run's detections (benchmark/reaction.py: the share of
    every batch since the change point, and SAC's output layers re-initialised where the flows reset F's)."""
    from stable_baselines3 import SAC

    from winflow_ros.benchmark.learners import SB3Policy
    from winflow_ros.benchmark.reaction import ReactingReplayBuffer, ReactionResetCallback

    seed, fault, path, steps, eval_every, reaction = job
    torch.set_num_threads(1)
    model = SAC.load(Path(path) / "model.zip", env=make_env(fault=fault, seed=derived_seed(seed, 1)), device="cpu")
    model.load_replay_buffer(Path(path) / "replay.pkl")
    if model.replay_buffer.pos + steps >= model.replay_buffer.buffer_size:
        raise ValueError(f"{path}: a buffer of {model.replay_buffer.buffer_size} has no room for {steps} more steps")
    model.set_random_seed(derived_seed(seed, model.num_timesteps))  # the same stream with and without the reaction
    callback = None
    if reaction is not None:
        model.replay_buffer = ReactingReplayBuffer.from_buffer(model.replay_buffer, reaction)
        callback = ReactionResetCallback(reaction, lambda step: derived_seed(seed, step))
    name = "transferred SAC" if reaction is None else SAC_REACTION
    eval_env = make_env(fault=fault)
    curve = [(0, evaluate(eval_env, SB3Policy(model), EVAL_EPISODES, DEFAULT_EVAL_SEED)[0])]
    for done in range(eval_every, steps + 1, eval_every):
        model.learn(total_timesteps=eval_every, reset_num_timesteps=False, callback=callback)
        curve.append((done, evaluate(eval_env, SB3Policy(model), EVAL_EPISODES, DEFAULT_EVAL_SEED)[0]))
    print(f"  {name} {fault} seed {seed}: evals {[round(m, 2) for _, m in curve[-3:]]}", flush=True)
    return {"name": name, "fault": fault, "seed": seed, "curve": curve}


def replayed_reaction(run: dict[str, Any], values: dict[str, Any]) -> ReplayReaction:
    """The reaction of a saved flow run (a --out file's), for SAC to replay: its detections under the fault
    that reacted, with the reaction settings `values` of the run's config."""
    if not values["reaction"] or values["adapt_steps"] < 1:
        raise SystemExit(f"--sac-reaction: {run['name']} does not react (reaction, adapt_steps: "
                         f"{values['reaction']}, {values['adapt_steps']})")
    return ReplayReaction.from_detections(
        [d for d in run["detections"] if 0 < d["after_switch"] <= run["repair_step"]], values,
        f"{run['name']} {run['fault']} seed {run['seed']}")


def final(run: dict[str, Any]) -> float:
    return statistics.fmean(mean for _, mean in run["curve"][-3:])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--normal-steps", type=int, default=15_000)
    parser.add_argument("--fault-steps", type=int, default=10_000)
    parser.add_argument("--repair-steps", type=int, default=0, help="env steps on the repaired arm after the fault phase")
    parser.add_argument("--eval-every", type=int, default=1_000)
    parser.add_argument("--faults", nargs="+", default=["actuator_damage", "reduced_rom"],
                        choices=list(CONDITION_FAULTS.values()), help="none: the intact arm trained on")
    parser.add_argument("--normal-config", default="",
                        help="field=value,...: changes to config/winflownets.yaml for the normal phases; every --config "
                             "starts from them")
    parser.add_argument("--config", action="append", help="name:field=value,... (runtime fields, set at the switch)")
    parser.add_argument("--sac", action="store_true", help="also SB3 SAC trained from scratch under each fault")
    parser.add_argument("--sac-seeds", type=int, nargs="+", default=None, help="seeds of the SAC runs (default: --seeds)")
    parser.add_argument("--fresh", action="store_true", help="also the default WINFlowNets from scratch under each fault")
    parser.add_argument("--sac-transfer", action="store_true",
                        help="also SB3 SAC trained on the intact arm for --normal-steps, then under each fault")
    parser.add_argument("--sac-reaction", default=None, metavar="RUNS.json",
                        help="also SAC as --sac-transfer (the same normal phase), replaying under each fault the "
                             "reaction of the saved run (an --out file) of the first --config at its detections")
    parser.add_argument("--references-only", action="store_true",
                        help="only the reference runs asked for (--sac, --fresh, --sac-transfer, --sac-reaction): no "
                             "flow normal phase "
                             "and no --config run (merge with a probe's --out by --from-json)")
    parser.add_argument("--jobs", type=int, default=1)
    parser.add_argument("--cache", default="/tmp/winflow_adaptation_cache", help="folder of the normal-phase agents")
    parser.add_argument("--out", default=None, help="write every curve and detection as JSON")
    parser.add_argument("--final-at", type=int, default=None,
                        help="read every run only up to this many env steps after its switch (fresh runs: from their "
                             "start): its final is the mean of the 3 evaluations there, later detections are left out "
                             "and the sampled final is not known (nan)")
    parser.add_argument("--from-json", nargs="+", default=None,
                        help="print the tables of saved --out files instead of running (several: their runs merged, "
                             "the normal phases counted once per seed)")
    args = parser.parse_args()
    if args.references_only and not (args.sac or args.fresh or args.sac_transfer or args.sac_reaction):
        parser.error("--references-only needs --sac, --fresh, --sac-transfer or --sac-reaction")
    torch.set_num_threads(1)
    normal_changes = parse_changes(args.normal_config)
    base_config = default_config().replace(**normal_changes)  # read once: a config file edited later changes nothing
    base = base_config.to_dict()
    configs = [(name, config.to_dict()) for name, config in
               (parse_config(spec, base_config) for spec in args.config or ["default:"])]
    print(f"adaptation probe: {args.normal_steps} normal + {args.fault_steps} fault (+ {args.repair_steps} repaired) "
          f"env steps, seeds {args.seeds}, evaluation every {args.eval_every} steps on {EVAL_EPISODES} fixed episodes")
    zero_torque = {}
    for fault in args.faults:
        condition = next(name for name, effect in CONDITION_FAULTS.items() if effect == fault)  # none: the intact arm
        levels = reference_levels(condition, DEFAULT_EVAL_SEED, EVAL_EPISODES)
        zero_torque[fault] = levels["zero torque"]
        print(f"  {fault}: zero torque {levels['zero torque']:.2f}, uniform random {levels['uniform random']:.2f}")
    if args.from_json:
        normals, runs = merge_saved([json.loads(Path(path).read_text()) for path in args.from_json])
    else:
        normals, runs = run_all(args, base, normal_changes, configs)
    if args.final_at is not None:
        runs = [up_to(run, args.final_at) for run in runs]
    print(f"false alarms in the normal phases: {sum(n['false_alarms'] for n in normals)} over "
          f"{len(normals) * args.normal_steps} env steps")
    print_tables(runs, base, configs, zero_torque, args)


def up_to(run: dict[str, Any], steps: int) -> dict[str, Any]:
    """A run as it stood `steps` env steps after its switch (a longer run read at a shorter probe's length)."""
    if run["curve"][-1][0] < steps:
        raise SystemExit(f"{run['name']} {run['fault']} seed {run['seed']} ends {run['curve'][-1][0]} steps after its "
                         f"switch, before --final-at {steps}")
    cut = {**run, "curve": [point for point in run["curve"] if point[0] <= steps]}
    if "detections" in run:
        cut["detections"] = [d for d in run["detections"] if d["after_switch"] <= steps]
        cut["sampled_final"] = float("nan")
    return cut


def merge_saved(saved: list[dict[str, Any]]) -> tuple[list, list]:
    """(normal phases, runs) of several --out files of one normal-phase cache: each seed's normal phase once, each
    (config, fault, seed) run once (the later file's where both hold it)."""
    normals = {normal["seed"]: normal for file in saved for normal in file["normals"]}
    runs = {(run["name"], run["fault"], run["seed"]): run for file in saved for run in file["runs"]}
    return list(normals.values()), list(runs.values())


def replayed_reactions(args: argparse.Namespace, config: tuple[str, dict[str, Any]]) -> dict[tuple[str, int], ReplayReaction]:
    """{(fault, seed): the reaction SAC replays}: from --sac-reaction's runs of the first --config (its name and
    settings), refused before anything trains where a (fault, seed) has no run or the run is shorter."""
    name, values = config
    saved = {(run["fault"], run["seed"]): run for run in json.loads(Path(args.sac_reaction).read_text())["runs"]
             if run["name"] == name}
    sac_seeds = args.seeds if args.sac_seeds is None else args.sac_seeds
    missing = [key for key in ((fault, seed) for fault in args.faults for seed in sac_seeds)
               if key not in saved or saved[key]["repair_step"] < args.fault_steps]
    if missing:
        raise SystemExit(f"--sac-reaction: {args.sac_reaction} has no run of {name!r} of {args.fault_steps} fault "
                         f"steps for (fault, seed) {missing}")
    return {key: replayed_reaction(saved[key], values) for key in ((f, s) for f in args.faults for s in sac_seeds)}


def run_all(args: argparse.Namespace, base: dict[str, Any], normal_changes: dict[str, Any],
            configs: list[tuple[str, dict[str, Any]]]) -> tuple[list, list]:
    """Every run of the probe on a pool of args.jobs processes; each finished run is written to args.out at once."""
    if not args.references_only:
        check_cached_normal_phases(base, normal_changes, args)
    pool = multiprocessing.get_context("spawn").Pool(args.jobs)
    sac_seeds = args.seeds if args.sac_seeds is None else args.sac_seeds
    reactions = replayed_reactions(args, configs[0]) if args.sac_reaction else {}
    sac_normals = ([pool.apply_async(sac_normal_phase, ((seed, args.normal_steps, args.cache),)) for seed in sac_seeds]
                   if args.sac_transfer or reactions else [])
    normals = ([] if args.references_only else
               pool.map(normal_phase, [(base, normal_changes, seed, args.normal_steps, args.eval_every, args.cache)
                                       for seed in args.seeds], chunksize=1))
    jobs = [(name, changes, normal["seed"], fault, normal["path"], args.fault_steps, args.repair_steps, args.eval_every)
            for fault in args.faults for normal in normals for name, changes in configs]  # one fault's runs first
    fresh_jobs = [(seed, fault, args.fault_steps, args.eval_every) for seed in args.seeds for fault in args.faults]
    sac_jobs = [(seed, fault, args.fault_steps, args.eval_every) for seed in sac_seeds for fault in args.faults]
    pending = [pool.apply_async(fault_phase, (job,)) for job in jobs]
    pending += [pool.apply_async(fresh_sac, (job,)) for job in sac_jobs] if args.sac else []
    pending += [pool.apply_async(fresh_flow, ((base, *job),)) for job in fresh_jobs] if args.fresh else []
    for normal in (result.get() for result in sac_normals):
        replays = ([None] if args.sac_transfer else []) + ([True] if reactions else [])
        pending += [pool.apply_async(sac_fault_phase, ((normal["seed"], fault, normal["path"], args.fault_steps,
                                                        args.eval_every,
                                                        reactions[fault, normal["seed"]] if replay else None),))
                    for fault in args.faults for replay in replays]
    runs = []
    for result in pending:  # each finished run is written at once: a stopped sweep keeps what it did
        runs.append(result.get())
        if args.out:
            Path(args.out).write_text(json.dumps({"normal_config": normal_changes, "normals": normals, "runs": runs},
                                                 indent=1))
    pool.close()
    return normals, runs


def print_tables(runs: list[dict[str, Any]], base: dict[str, Any], configs: list[tuple[str, dict[str, Any]]],
                 zero_torque: dict[str, float], args: argparse.Namespace) -> None:
    """Per fault: every config's and reference's final return, recovery, detections; paired differences."""
    changes = {name: {k: v for k, v in values.items() if k != "seed" and base.get(k) != v} for name, values in configs}
    present = {run["name"] for run in runs}
    references = [name for name in ("fresh SAC", "transferred SAC", SAC_REACTION, "fresh WINFlowNets") if name in present]
    for fault in args.faults:
        fault_runs = [run for run in runs if run["fault"] == fault]
        # Recovery (analysis.metrics): within 10 % of the fresh SAC level's margin over zero torque on
        # these evaluation episodes, and staying there for 2 evaluations.
        fresh = [final(run) for run in fault_runs if run["name"] == "fresh SAC"]
        threshold = (metrics.recovery_threshold(statistics.fmean(fresh), zero_torque[fault]) if fresh else None)
        print(f"{fault}:" + (f" fresh SAC level {statistics.fmean(fresh):.2f}, recovery threshold {threshold:.2f}"
                             if fresh else ""))
        names = [name for name, _ in configs] + references
        width = max(len(name) for name in names)
        for name in names:
            mine = [run for run in fault_runs if run["name"] == name]
            if not mine:  # merged files (--from-json) need not hold every config under every fault
                continue
            finals = [final(run) for run in mine]
            line = f"  {name:{width}s} final {statistics.fmean(finals):7.2f} +- {statistics.pstdev(finals):.2f}"
            if not name.startswith("fresh"):  # a fresh learner has no switch: its curve starts at its first evaluation
                line += f" | at the switch {statistics.fmean(run['curve'][0][1] for run in mine):6.2f}"
                # every evaluation after the switch, and how far one moves from the next: level and stability
                after = [[mean for _, mean in run["curve"][1:]] for run in mine]
                swings = [statistics.fmean(abs(b - a) for a, b in zip(c, c[1:])) for c in after if len(c) > 1]
                line += (f" | phase mean {statistics.fmean(statistics.fmean(c) for c in after if c):6.2f}, swing "
                         f"{statistics.fmean(swings) if swings else math.nan:.2f}")
            if threshold is not None:
                recovered = [metrics.steps_to_recover([step for step, _ in run["curve"]], [m for _, m in run["curve"]],
                                                      threshold, window=2) for run in mine]
                line += f" | recovered after {recovered}"
            if name not in references:
                under_fault = [[d for d in run["detections"] if d["after_switch"] <= run["repair_step"]] for run in mine]
                delays = [found[0]["after_switch"] if found else None for found in under_fault]
                reverts = [next((d["after_repair"] for d in run["detections"] if d["after_repair"] > 0), None) for run in mine]
                extra = [max(0, len(found) - 1) for found in under_fault]
                # the share of transitions the first detection found changed (None: run stored before it was measured)
                changed = [round(found[0]["changed_share"], 2) if found and "changed_share" in found[0] else None
                           for found in under_fault]
                line += (f" | sampled {statistics.fmean(run['sampled_final'] for run in mine):6.2f} | detected after "
                         f"{delays} (changed {changed}) | extra detections {extra}")
                if args.repair_steps:
                    line += f" | repair detected after {reverts}"
                line += f" | {changes[name]}"
            print(line)
        for name in [name for name, _ in configs[1:]] + references:
            difference = paired_difference(fault_runs, name, configs[0][0])
            if difference is not None:
                mean, low, high, count = difference
                print(f"  {name} - {configs[0][0]}: {mean:+.2f} [{low:+.2f}, {high:+.2f}] over {count} seeds")


if __name__ == "__main__":
    main()
