"""Planner speed and success on this machine: `python -m fallrec.training.planner.bench`.

    1. default config, one robot, one trial per fallen posture: control steps/s and real-time factor of the
       planner (its compute alone, and with the env's own step), split into getting up and holding;
    2. the teacher: cost of `label()` per labelled state, for a batch of env robots in fallen states, and how far
       two cold labels of the same states differ (a DAgger target's noise) against how far labels of different
       states differ;
    3. --sweep: candidates x horizon vs success, time to stand and real-time factor (few trials each).

Every trial is one robot alone (num_envs=1), so the real-time factor is the single-robot one, not a batch
average. Randomization is off unless --randomize. The numbers depend on what else runs on the CPU.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from fallrec.training.sim.config import TRIAL_ENV, env_cfg_from_overrides
from fallrec.training.sim.env import FallRecoveryEnv
from fallrec.training.sim.resets import FALLEN_POSTURES
from fallrec.training.sim.trials import (
    StepTimes,
    first_stand_s,
    reset_to_postures,
    run_trials,
    stand_then_fall,
    success,
)

from .sampling import PlannerCfg, PredictiveSampler


def make_env(num_envs: int, randomize: bool, seed: int, nthread: int) -> FallRecoveryEnv:
    cfg = env_cfg_from_overrides({**TRIAL_ENV, "nthread": nthread, "randomization.enabled": randomize})
    return FallRecoveryEnv(cfg, num_envs=num_envs, seed=seed)


@dataclass
class Trial:
    posture: str
    success: bool              # the success rule (sim/trials.py), as evaluation's S
    standing_at_end: bool
    first_stand_s: float | None
    steps: int
    planner_s: float           # wall time inside planner.act
    env_s: float               # wall time inside env.step
    hold_steps: int            # control steps taken in the planner's holding mode
    hold_planner_s: float


def run_trial(env: FallRecoveryEnv, planner: PredictiveSampler, posture: str, seconds: float, seed: int) -> Trial:
    import torch

    env.rng = np.random.default_rng(seed)
    reset_to_postures(env, [posture])
    planner.reset()
    times, holding = StepTimes(), StepTimes()  # holding: the planner's steps in its holding mode

    def act(obs):
        hold = bool(planner._holding(np.array([0]))[0])
        t0 = time.perf_counter()
        a = planner.act()
        if hold:
            holding.steps += 1
            holding.act_s += time.perf_counter() - t0
        return torch.from_numpy(a)

    rec = run_trials(env, act, 1, int(round(seconds / env.step_dt)), times=times)
    crit = env.criteria
    first = first_stand_s(stand_then_fall(rec, crit)[0], rec.dt)[0]
    return Trial(posture, bool(success(rec, crit)[0]),
                 bool(crit.standing(rec.base_height[0, -1], rec.uprightness[0, -1])),
                 None if np.isnan(first) else float(first), times.steps, times.act_s, times.env_s, holding.steps,
                 holding.act_s)


def summarize(trials: list[Trial], step_dt: float) -> dict:
    steps = sum(t.steps for t in trials)
    planner_s = sum(t.planner_s for t in trials)
    env_s = sum(t.env_s for t in trials)
    hold_steps, hold_s = sum(t.hold_steps for t in trials), sum(t.hold_planner_s for t in trials)
    up_steps, up_s = steps - hold_steps, planner_s - hold_s
    firsts = [t.first_stand_s for t in trials if t.first_stand_s is not None]
    return {
        "trials": len(trials), "success": sum(t.success for t in trials),
        "standing_at_end": sum(t.standing_at_end for t in trials),
        "median_first_stand_s": float(np.median(firsts)) if firsts else None,
        "max_first_stand_s": max(firsts) if firsts else None,
        "control_steps_per_s": steps / planner_s,
        "ms_per_control_step": 1e3 * planner_s / steps,
        "rtf_planner": steps * step_dt / planner_s,
        "rtf_with_env": steps * step_dt / (planner_s + env_s),
        "rtf_getting_up": up_steps * step_dt / up_s if up_s > 0 else None,
        "rtf_holding": hold_steps * step_dt / hold_s if hold_s > 0 else None,
        "per_trial": [asdict(t) for t in trials],
    }


def run_config(cfg: PlannerCfg, trials: int, seconds: float, randomize: bool, seed: int, nthread: int) -> dict:
    env = make_env(1, randomize, seed, nthread)
    planner = PredictiveSampler(env, cfg)
    try:
        out = [run_trial(env, planner, FALLEN_POSTURES[i % 4], seconds, seed + i) for i in range(trials)]
    finally:
        planner.close()
        env.close()
    return summarize(out, env.step_dt)


def label_cost(cfg: PlannerCfg, robots: int, seed: int, nthread: int) -> dict:
    """Teacher cost: label() of `robots` env robots in fallen states (cold start, the DAgger worst case); and its
    agreement: a second cold label of the same states (label() does not step the env), as the mean squared
    difference per action element, beside the variance of the labels across the robots (both in the action
    space the env applies). A second label equal up to sampling noise would differ by ~0; independent draws of
    one distribution differ by twice its variance."""
    env = make_env(robots, False, seed, nthread)
    ids = np.arange(robots)
    for k, posture in enumerate(FALLEN_POSTURES[:robots]):
        env.reset_envs(ids[ids % len(FALLEN_POSTURES) == k], posture=posture)
    planner = PredictiveSampler(env, cfg)
    try:
        planner.label()  # warm-up (allocations)
        planner.reset()
        t0 = time.perf_counter()
        a = planner.label()
        wall = time.perf_counter() - t0
        planner.reset()
        b = planner.label()
    finally:
        planner.close()
        env.close()
    return {"robots": robots, "iterations": cfg.label_iterations, "ms_per_label": 1e3 * wall / robots,
            "labels_per_s": robots / wall, "finite": bool(np.isfinite(a).all()),
            "repeat_mse": float(np.mean((a - b) ** 2)), "across_states_var": float(a.var(axis=0).mean())}


def _fmt(x, f: str = ".2f") -> str:
    return "-" if x is None else f"{x:{f}}"


def print_row(name: str, s: dict) -> None:
    print(f"{name:>22}  success {s['success']}/{s['trials']}  at end {s['standing_at_end']}/{s['trials']}  "
          f"stand median {_fmt(s['median_first_stand_s'])} s (max {_fmt(s['max_first_stand_s'])})  "
          f"{s['control_steps_per_s']:6.1f} steps/s  {s['ms_per_control_step']:6.1f} ms/step  "
          f"RTF {s['rtf_planner']:.2f}x (with env {s['rtf_with_env']:.2f}x; getting up "
          f"{_fmt(s['rtf_getting_up'])}x, holding {_fmt(s['rtf_holding'])}x)", flush=True)


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(prog="python -m fallrec.training.planner.bench", description=__doc__.split("\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--trials", type=int, default=4, help="single-robot trials of the default config")
    p.add_argument("--seconds", type=float, default=6.0, help="simulated seconds per trial")
    p.add_argument("--label-robots", type=int, default=32, help="robots labelled at once (0: skip)")
    p.add_argument("--sweep", action="store_true", help="also sweep candidates x horizon")
    p.add_argument("--candidates", default="16,32", help="sweep: comma-separated num_candidates")
    p.add_argument("--horizons", default="0.4,0.6", help="sweep: comma-separated horizon_s")
    p.add_argument("--sweep-trials", type=int, default=4)
    p.add_argument("--randomize", action="store_true", help="training domain randomization on")
    p.add_argument("--threads", type=int, default=2, help="physics threads (the env's pool, shared)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", type=Path)
    args = p.parse_args(argv)
    base = PlannerCfg(seed=args.seed)
    print(f"planner defaults: {base.num_candidates} candidates ({base.hold_candidates} holding), horizon "
          f"{base.horizon_s} s, knots every {base.knot_spacing_s} s, replan {base.replan_interval_s} s "
          f"({base.hold_replan_interval_s} s holding), noise {base.noise_rad} rad; {args.threads} threads")
    report: dict = {"config": asdict(base), "threads": args.threads, "randomize": args.randomize}
    report["default"] = run_config(base, args.trials, args.seconds, args.randomize, args.seed, args.threads)
    print_row("default", report["default"])
    if args.label_robots:
        report["label"] = lab = label_cost(base, args.label_robots, args.seed, args.threads)
        print(f"{'teacher label()':>22}  {lab['robots']} robots, {lab['iterations']} iterations: "
              f"{lab['ms_per_label']:.1f} ms per labelled state ({lab['labels_per_s']:.1f} labels/s); a second "
              f"cold label of the same states differs by {lab['repeat_mse']:.2f} (mean squared), labels of "
              f"different states vary by {lab['across_states_var']:.2f}")
    if args.sweep:
        report["sweep"] = []
        for k in (int(x) for x in args.candidates.split(",")):
            for h in (float(x) for x in args.horizons.split(",")):
                cfg = replace(base, num_candidates=k, horizon_s=h)
                s = run_config(cfg, args.sweep_trials, args.seconds, args.randomize, args.seed, args.threads)
                report["sweep"].append({"num_candidates": k, "horizon_s": h, **s})
                print_row(f"K={k} H={h:g}s", s)
    if args.json:
        args.json.write_text(json.dumps(report, indent=1))
    return report


if __name__ == "__main__":
    main()
