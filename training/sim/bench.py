"""`fallrec-bench`: the env's policy-steps/s against raw `mujoco.rollout` on the same models and threads.

Both sides step the same N robots (same per-robot models, same thread count, `decimation` substeps per
policy step). The env side adds everything else: targets, latency, assist force, observations, rewards,
randomization, curricula and resets. Ratio = env / raw; the goal is >= 0.90.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch


def measure(num_envs: int, steps: int, nthread: int, seed: int = 0, rounds: int = 5) -> dict[str, float]:
    from mujoco import rollout

    from .config import EnvCfg
    from .env import FallRecoveryEnv

    env = FallRecoveryEnv(EnvCfg(nthread=nthread), num_envs=num_envs, seed=seed)
    rng = np.random.default_rng(seed)
    # Spread episode phases as training does (rsl-rl's init_at_random_ep_len), so resets happen every step.
    env.episode_length_buf[:] = torch.from_numpy(rng.integers(0, env.max_episode_length, num_envs))
    actions = [torch.from_numpy(rng.normal(0, 0.5, (num_envs, env.num_actions)).astype(np.float32))
               for _ in range(8)]
    for k in range(10):  # warm up: caches, thread pool, first resets
        env.step(actions[k % 8])

    # Raw rollout: the same call the env makes, nothing around it, from the env's current states. Raw and env
    # blocks alternate and the best block of each counts, so load from other processes hits both alike.
    out_state, out_sensors = np.zeros_like(env._out_state), np.zeros_like(env._out_sensors)
    raw_best = env_best = float("inf")
    block = max(1, steps // rounds)
    with rollout.Rollout(nthread=nthread) as r:
        for _ in range(rounds):
            state, control = env.state.copy(), env._control.copy()
            t0 = time.perf_counter()
            for _ in range(block):
                r.rollout(env.models, env._datas, state, control, control_spec=env._control_spec,
                          nstep=env.cfg.decimation, state=out_state, sensordata=out_sensors, skip_checks=True)
                state[:] = out_state[:, -1]
            raw_best = min(raw_best, time.perf_counter() - t0)
            t0 = time.perf_counter()
            for k in range(block):
                env.step(actions[k % 8])
            env_best = min(env_best, time.perf_counter() - t0)
    env.close()
    raw, ours = num_envs * block / raw_best, num_envs * block / env_best
    return {"num_envs": num_envs, "nthread": nthread, "steps": steps, "raw_policy_steps_per_s": raw,
            "env_policy_steps_per_s": ours, "ratio": ours / raw, "unstable": env.unstable_count}


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--num-envs", type=int, default=1024)
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--nthread", type=int, default=2)
    p.add_argument("--profile", action="store_true", help="print where the env's own time goes")
    a = p.parse_args(argv)
    if a.num_envs < 1 or a.steps < 1 or a.nthread < 1:
        p.error("--num-envs, --steps and --nthread must be positive")
    torch.set_num_threads(1)
    if a.profile:
        import cProfile
        import pstats

        cProfile.runctx("measure(a.num_envs, a.steps, a.nthread)", globals(), locals(), "/tmp/fallrec-bench.prof")
        pstats.Stats("/tmp/fallrec-bench.prof").sort_stats("cumulative").print_stats(25)
        return
    r = measure(a.num_envs, a.steps, a.nthread)
    print(f"N={r['num_envs']} threads={r['nthread']} steps={r['steps']}")
    print(f"raw mujoco.rollout : {r['raw_policy_steps_per_s']:10.0f} policy-steps/s")
    print(f"FallRecoveryEnv    : {r['env_policy_steps_per_s']:10.0f} policy-steps/s")
    print(f"ratio env/raw      : {r['ratio']:10.3f}   (goal >= 0.90)")


if __name__ == "__main__":
    main()
