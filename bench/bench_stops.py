"""How often a node fails to stop cleanly: the main job run N times, each node's exit code counted.

Run from the repository root (about 25 s per repeat on 2 cores):
  .venv/bin/python bench/bench_stops.py [--repeats 10] [--steps 400] [--repo PATH] [--busy-loops 2]

Each repeat is a short main job (warm-up 150 steps, actuator_damage halfway); at its end the job
stops the policy, the fault injector, the sim and the recorder with SIGINT and prints each exit
code. `--busy-loops` extra processes spin on the CPU meanwhile, as a loaded CI machine would.
`--repo` runs another checkout's main job with this venv (e.g. a git worktree of an older commit),
so a fix and the code before it are measured the same way.
"""
from __future__ import annotations

import argparse
import collections
import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
STOPPED = re.compile(r"\[main_job\] stopped (\w+) \(exit code (-?\d+)\)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--steps", type=int, default=400)
    parser.add_argument("--repo", type=Path, default=REPO_ROOT, help="checkout whose main job runs")
    parser.add_argument("--busy-loops", type=int, default=2, help="CPU-spinning processes during the runs")
    args = parser.parse_args()
    repo = args.repo.resolve()
    env = dict(os.environ, PYTHONPATH=str(repo), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    busy = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(args.busy_loops)]
    codes: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    try:
        with tempfile.TemporaryDirectory() as scratch:
            for repeat in range(args.repeats):
                result = subprocess.run(
                    [sys.executable, "-m", "winflow_ros.main_job", "--steps", str(args.steps), "--warmup-steps", "150",
                     "--fault", "actuator_damage", "--out", str(Path(scratch) / f"run{repeat}"),
                     "--domain-id", str(150 + repeat % 50)],
                    cwd=repo, env=env, capture_output=True, text=True, timeout=600)
                stops = STOPPED.findall(result.stdout)
                for node, code in stops:
                    codes[node][int(code)] += 1
                bad = [f"{node} {code}" for node, code in stops if code != "0"]
                print(f"repeat {repeat + 1}: job exit {result.returncode}"
                      + (f", nodes not stopped cleanly: {', '.join(bad)}" if bad else ""), flush=True)
    finally:
        for process in busy:
            process.kill()
            process.wait()
    print(f"\n{repo}: {args.repeats} main jobs of {args.steps} steps, {args.busy_loops} busy loops")
    for node, counter in sorted(codes.items()):
        clean = counter[0]
        print(f"  {node:15s} clean stops {clean} of {sum(counter.values())}"
              + (f"; other exit codes {dict((c, n) for c, n in counter.items() if c != 0)}" if clean < sum(counter.values()) else ""))


if __name__ == "__main__":
    main()
