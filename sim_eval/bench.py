"""``python -m sim_eval.bench``: stepping speed and oracle success of a suite, printed and written as JSON.

* steps/s, state only: control steps (each ``n_sub_steps`` MuJoCo steps) with
  a fixed action, and raw ``mj_step`` calls, measured in this process;
* steps/s with a 64x64 offscreen camera (skipped with the reason if no GL);
* oracle success over ``--seeds`` evaluation seeds per task.

Single-threaded by construction (MuJoCo steps one model on one thread); the
numbers depend on the machine's load: the JSON records the load average.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from manager.errors import ConfigError
from sim_eval.demonstrations import EVAL_SEED_BASE
from sim_eval.suites import get_suite


def steps_per_second(suite_name: str, task: str, *, steps: int, cameras: bool = False) -> dict[str, float]:
    suite = get_suite(suite_name)
    env: Any = suite.make_env(task, EVAL_SEED_BASE, cameras=cameras)
    env.reset()
    action = np.array([0.3, -0.2])
    start = time.perf_counter()
    for _ in range(steps):
        _, _, done, _ = env.step(action)
        if done:
            env.reset()
    elapsed = time.perf_counter() - start
    sub = int(getattr(env, "n_sub_steps", 1))
    env.close()
    return {"control_steps_per_s": steps / elapsed, "physics_steps_per_s": steps * sub / elapsed, "n_sub_steps": sub}


def oracle_success(suite_name: str, seeds: int) -> dict[str, dict[str, float]]:
    suite = get_suite(suite_name)
    out = {}
    for info in suite.tasks():
        ok, lengths = 0, []
        for seed in range(EVAL_SEED_BASE, EVAL_SEED_BASE + seeds):
            env: Any = suite.make_env(info.name, seed)
            env.reset()
            done, result = False, {}
            while not done:
                _, _, done, result = env.step(env.oracle_action())
            ok += bool(result["success"])
            lengths.append(int(result["steps"]))
        out[info.name] = {
            "successes": ok,
            "episodes": seeds,
            "success_rate": ok / seeds,
            "mean_steps": float(np.mean(lengths)),
        }
    return out


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sim_eval.bench", description=__doc__.splitlines()[0])
    parser.add_argument("--suite", default="coral-tabletop")
    parser.add_argument("--steps", type=int, default=20000)
    parser.add_argument("--seeds", type=int, default=100, help="oracle episodes per task")
    parser.add_argument("--json", default=None, help="write the results here (e.g. benchmarks/results/sim_eval.json)")
    args = parser.parse_args(argv)
    suite = get_suite(args.suite)
    task = suite.tasks()[0].name
    result: dict[str, Any] = {"suite": suite.name, "suite_version": suite.version, "load_average": os.getloadavg()}
    result["state_only"] = steps_per_second(args.suite, task, steps=args.steps)
    print(
        f"state only: {result['state_only']['control_steps_per_s']:.0f} control steps/s, "
        f"{result['state_only']['physics_steps_per_s']:.0f} MuJoCo steps/s (1 thread)"
    )
    try:
        result["camera_64"] = steps_per_second(args.suite, task, steps=max(200, args.steps // 20), cameras=True)
        print(f"with a 64x64 camera: {result['camera_64']['control_steps_per_s']:.0f} control steps/s")
    except ConfigError as exc:
        result["camera_64"] = {"skipped": exc.message}
        print(f"camera: skipped ({exc.message})")
    result["oracle"] = oracle_success(args.suite, args.seeds)
    worst = min(r["success_rate"] for r in result["oracle"].values())
    total = sum(r["successes"] for r in result["oracle"].values())
    for name, r in result["oracle"].items():
        print(f"oracle {name:<20} {r['successes']}/{r['episodes']}  mean {r['mean_steps']:.1f} steps")
    print(f"oracle overall {total}/{args.seeds * len(result['oracle'])}, worst task {100 * worst:.0f}%")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
