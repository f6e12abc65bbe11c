"""LIBERO on this machine: steps/s with and without cameras, one full episode per suite, policy-server overhead.

    .venv/bin/python benchmarks/libero_steps.py [--steps 200] [--suites libero_spatial,...] [--no-episodes]

Steps run through sim_eval.libero's worker bridge (the path an evaluation takes),
so the figures include the pipe round trip; the worker's in-process step rate is
printed next to them as the floor. A "full episode" is the suite's step limit
with no-op actions (what a failing policy costs; a success ends earlier). The
policy-server section times one request to our server (tiny model) against the
same model called in-process. Torch threads are pinned to 1 (printed).
Writes benchmarks/results/libero_steps.json.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np
import torch

THREADS = 1


def _rate(env: object, steps: int) -> float:
    rng = np.random.default_rng(0)
    t = time.perf_counter()
    for _ in range(steps):
        a = np.concatenate([rng.uniform(-0.2, 0.2, 6), [-1.0]])
        env.step(a)  # type: ignore[attr-defined]
    return steps / (time.perf_counter() - t)


def bench_steps(steps: int) -> dict[str, float]:
    from sim_eval.libero import LiberoSuite

    out: dict[str, float] = {}
    suite = LiberoSuite("libero_spatial")
    try:
        task = suite.tasks()[0].name
        for cams in (False, True):
            t = time.perf_counter()
            env = suite.make_env(task, 0, cameras=cams, max_steps=10**6)
            env.reset()
            out[f"build_reset_s_{'cameras' if cams else 'state'}"] = time.perf_counter() - t
            out[f"steps_per_s_{'cameras_128px_2cams' if cams else 'state_only'}"] = _rate(env, steps)
            env.close()
    finally:
        suite.close()
    return out


def bench_episodes(suites: list[str]) -> dict[str, dict[str, float]]:
    from sim_eval.libero import MAX_STEPS, LiberoSuite

    out = {}
    for name in suites:
        suite = LiberoSuite(name)
        try:
            task = suite.tasks()[0].name
            t = time.perf_counter()
            env = suite.make_env(task, 0)
            env.reset()
            build = time.perf_counter() - t
            t = time.perf_counter()
            n, done = 0, False
            while not done:
                _, _, done, _ = env.step(np.array([0, 0, 0, 0, 0, 0, -1.0]))
                n += 1
            run = time.perf_counter() - t
            env.close()
            out[name] = {
                "max_steps": MAX_STEPS[name],
                "steps": n,
                "build_reset_s": build,
                "episode_s": run,
                "total_s": build + run,
            }
            print(f"{name}: {n} steps in {run:.1f}s (+{build:.1f}s build/reset)", flush=True)
        finally:
            suite.close()
    return out


def bench_protocol(n: int = 300) -> dict[str, float]:
    from sim_eval.compat import backbone_hash
    from sim_eval.policy import build_policy
    from sim_eval.policy_server import CoralPolicy, PolicyClient, PolicyServer

    model = build_policy(["pick up the bowl"], obs_tokens=2, obs_token_dim=4, action_dim=7, chunk=8)
    state = np.zeros(8, np.float32)
    t = time.perf_counter()
    for _ in range(n):
        model.act(["pick up the bowl"], state[None])
    local = (time.perf_counter() - t) / n
    with (
        PolicyServer(CoralPolicy(model, backbone_hash=backbone_hash(model)), port=0) as server,
        PolicyClient(server.url) as client,
    ):
        obs = {
            "prompt": "pick up the bowl",
            "observation/state": state,
            "observation/image": np.zeros((224, 224, 3), np.uint8),
            "observation/wrist_image": np.zeros((224, 224, 3), np.uint8),
        }
        client.infer(obs)
        t = time.perf_counter()
        for _ in range(n):
            client.infer(obs)
        remote = (time.perf_counter() - t) / n
    return {
        "in_process_ms": local * 1e3,
        "server_round_trip_ms": remote * 1e3,
        "overhead_ms": (remote - local) * 1e3,
        "ratio": remote / local,
        "request_bytes_approx": 2 * 224 * 224 * 3,
    }


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--suites", default="libero_spatial,libero_object,libero_goal,libero_10")
    p.add_argument("--no-episodes", action="store_true")
    p.add_argument("--out", type=Path, help="where to write the JSON (default benchmarks/results/libero_steps.json)")
    args = p.parse_args()
    torch.set_num_threads(THREADS)
    print(f"torch threads: {THREADS}", flush=True)
    result: dict[str, object] = {"machine": platform.platform(), "torch_threads": THREADS}
    result["protocol"] = bench_protocol()
    print("policy server:", json.dumps(result["protocol"]), flush=True)
    result["steps"] = bench_steps(args.steps)
    print("steps:", json.dumps(result["steps"]), flush=True)
    if not args.no_episodes:
        result["episodes"] = bench_episodes(args.suites.split(","))
    out = args.out or Path(__file__).parent / "results" / "libero_steps.json"
    out.write_text(json.dumps(result, indent=2))
    print(f"-> {out}")


if __name__ == "__main__":
    main()
