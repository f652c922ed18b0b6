"""When do the feet move after a get-up? Foot speed aligned at the first stand, for the policy and the planner.

    python -m tools.catch_steps --checkpoint assets/policy/policy.pt planner --trials 40 \
        --out assets/policy/eval/catch_steps.html

Runs fallrec-eval's trials (training/eval/rollout.py `trial_batches`, flat ground, the training randomization) and
prints, per controller, the horizontal path length of both feet (cm) in windows around the first stand (the
second before it, 0-0.5 s after, 0.5-2 s, 2 s to the end), the number of steps after standing (runs of control
steps in which a foot moves faster than 0.25 m/s: 0.5 cm per 20 ms) and a plot of the median and 90th-percentile
foot speed against the time since the first stand. Issue 26's question: are the catch steps part of the rise,
the moment of standing, or later?
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from fallrec.training.eval.config import EvalCfg
from fallrec.training.eval.evaluate import planner_overrides
from fallrec.training.eval.report import write_figure
from fallrec.training.eval.rollout import load_controllers, trial_batches
from fallrec.training.sim.trials import first_true

STEP_SPEED = 0.25  # m/s: a foot faster than this is stepping (0.5 cm per 20 ms control step)
WINDOWS = (("rise: 1 s before", -1.0, 0.0), ("0-0.5 s after", 0.0, 0.5), ("0.5-2 s after", 0.5, 2.0),
           ("2 s after to the end", 2.0, np.inf))
WIDTH_LAGS = (0.0, 0.1, 0.5, 2.0)  # s after the first stand at which the feet's distance is reported
RISE_TOP = 0.95  # the rise ends when the base first reaches this fraction of its target height
STUCK_GRIP = 0.5  # friction at and above which a stuck rise is reported apart


def feet_apart(feet_xy: np.ndarray) -> np.ndarray:
    """(N, T) horizontal distance between the left and the right foot, m."""
    return np.linalg.norm(feet_xy[:, :, 0] - feet_xy[:, :, 1], axis=-1)


def foot_speed(feet_xy: np.ndarray, dt: float) -> np.ndarray:
    """(N, T, 2) horizontal speed of each foot (m/s) over each control step; the first step is 0."""
    v = np.linalg.norm(np.diff(feet_xy, axis=1), axis=-1) / dt
    return np.concatenate([np.zeros_like(v[:, :1]), v], axis=1)


def count_steps(moving: np.ndarray) -> np.ndarray:
    """(N,) number of runs of True along the last axis of (N, T) `moving`."""
    starts = moving & ~np.concatenate([np.zeros_like(moving[:, :1]), moving[:, :-1]], axis=1)
    return starts.sum(1)


def analyse(feet_xy: np.ndarray, t_stand: np.ndarray, valid: np.ndarray, dt: float) -> dict:
    """Per trial that stood: feet travel (cm) per window relative to the first stand and steps after it."""
    speed = foot_speed(feet_xy, dt) * valid[:, :, None]
    stood = t_stand >= 0
    t = (np.arange(feet_xy.shape[1])[None, :] - t_stand[:, None]) * dt   # s since the first stand
    travel = {}
    for name, lo, hi in WINDOWS:
        inside = (t > lo) & (t <= hi)
        travel[name] = (speed.sum(-1) * dt * 100.0 * inside).sum(1)[stood]
    after = (t > 0) & valid
    steps = sum(count_steps((speed[:, :, f] > STEP_SPEED) & after) for f in range(2))[stood]
    return {"travel_cm": travel, "steps": steps, "speed": speed[stood], "t": t[stood]}


def rise(base_height: np.ndarray, base_xy: np.ndarray, feet_xy: np.ndarray, t_stand: np.ndarray,
         valid: np.ndarray, dt: float, top: float) -> dict:
    """Per trial that stood: the base at the first stand (height, horizontal speed over the next 0.1 s), the time
    from the first stand until the base first reaches `top` (the end of the rise), the feet's and the base's
    horizontal travel (cm) from the first stand to that moment and from it to 2 s after the first stand, and the
    horizontal distance between the feet at WIDTH_LAGS after the first stand: is the robot still rising, lunging
    (the base moving) or closing a split (the feet moving) when it first counts as standing?"""
    stood = np.flatnonzero(t_stand >= 0)
    steps_01, steps_2 = max(1, round(0.1 / dt)), round(2.0 / dt)
    feet_speed = foot_speed(feet_xy, dt).sum(-1) * valid
    base_speed = np.linalg.norm(np.diff(base_xy, axis=1), axis=-1) / dt
    base_speed = np.concatenate([np.zeros_like(base_speed[:, :1]), base_speed], axis=1) * valid
    out = {k: [] for k in ("height", "base_speed", "t_top", "feet_rise", "feet_after", "base_rise", "base_after",
                           *(f"width_{lag}" for lag in WIDTH_LAGS))}
    width = feet_apart(feet_xy)
    for i in stood:
        t0 = t_stand[i]
        end = min(t0 + steps_2, base_height.shape[1])
        reached = np.flatnonzero((base_height[i, t0:end] >= top) & valid[i, t0:end])
        t_top = t0 + (reached[0] if reached.size else end - t0)
        out["height"].append(base_height[i, t0])
        out["base_speed"].append(base_speed[i, t0 + 1:t0 + 1 + steps_01].mean() if t0 + 1 < end else np.nan)
        for lag in WIDTH_LAGS:
            out[f"width_{lag}"].append(width[i, min(t0 + round(lag / dt), base_height.shape[1] - 1)])
        out["t_top"].append((t_top - t0) * dt if reached.size else np.nan)
        for name, v in (("feet", feet_speed), ("base", base_speed)):
            out[f"{name}_rise"].append(v[i, t0 + 1:t_top + 1].sum() * dt * 100.0)
            out[f"{name}_after"].append(v[i, t_top + 1:end].sum() * dt * 100.0)
    return {k: np.asarray(v, float) for k, v in out.items()}


def highest(base_height: np.ndarray, feet_xy: np.ndarray, t_stand: np.ndarray, valid: np.ndarray) -> dict:
    """Per trial that never stood: its highest base and the horizontal distance between the feet at that step
    (does a stuck rise stall in a split?)."""
    never = np.flatnonzero(t_stand < 0)
    h = np.where(valid, base_height, -np.inf)[never]
    at = h.argmax(1)
    return {"height": h[np.arange(len(never)), at], "width": feet_apart(feet_xy)[never, at]}


def profile(speed: np.ndarray, t: np.ndarray, dt: float, lo: float = -1.5, hi: float = 4.0):
    """Median and 90th percentile over trials of the summed foot speed at each time since the first stand."""
    grid = np.arange(round(lo / dt), round(hi / dt) + 1) * dt
    total = speed.sum(-1)
    rows = []
    for g in grid:
        at = np.isclose(t, g)
        v = total[at]
        rows.append((np.median(v), np.percentile(v, 90)) if v.size else (np.nan, np.nan))
    rows = np.array(rows)
    return grid, rows[:, 0], rows[:, 1]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tools.catch_steps", description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", nargs="+", default=["assets/policy/policy.pt"])
    p.add_argument("--trials", type=int, default=40)
    p.add_argument("--seed", type=int, default=11)
    p.add_argument("--slope-deg", type=float, default=None, help="ground slope (random uphill direction); "
                   "default flat")
    p.add_argument("--episode-s", type=float, default=None, help="trial length (default fallrec-eval's 10 s)")
    p.add_argument("--planner-set", action="append", default=[], metavar="FIELD=VALUE",
                   help="as fallrec-eval's: change the planner's config, e.g. cost.stance_width=20,20")
    p.add_argument("--out", type=Path, default=None, help="plotly page of the foot-speed profiles")
    args = p.parse_args(argv)
    cfg = EvalCfg(trials=args.trials, postures=("supine", "prone", "left", "right"), seed=args.seed,
                  batch_size=args.trials,
                  slope_deg=None if args.slope_deg is None else (args.slope_deg, args.slope_deg),
                  episode_s=args.episode_s, planner=planner_overrides(args.planner_set, "planner" in args.checkpoint))
    curves = []
    for controller in load_controllers(args.checkpoint):
        [batch] = trial_batches(controller, cfg)   # one batch: fallrec-eval's first, so the same trials
        traj, crit = batch.traj, batch.env.criteria
        t_stand = first_true(crit.standing(traj.base_height, traj.uprightness) & traj.valid)
        a = analyse(traj.feet_xy, t_stand, traj.valid, traj.dt)
        print(f"\n{controller.name}: {len(a['steps'])} of {args.trials} trials stood")
        stuck = highest(traj.base_height, traj.feet_xy, t_stand, traj.valid)
        if len(stuck["height"]):
            grip = batch.conditions["friction"][t_stand < 0] >= STUCK_GRIP
            for name, pick in (("all", np.ones_like(grip)), (f"friction >= {STUCK_GRIP}", grip),
                               (f"friction < {STUCK_GRIP}", ~grip)):
                if pick.any():
                    print(f"  never stood ({name}: {pick.sum()}): highest base median "
                          f"{np.median(stuck['height'][pick]) * 100:.1f} cm, feet apart there median "
                          f"{np.median(stuck['width'][pick]) * 100:.1f} cm")
        for name, v in a["travel_cm"].items():
            print(f"  feet travel {name:>22}: median {np.median(v):6.1f} cm, p90 {np.percentile(v, 90):6.1f} cm")
        print(f"  steps after standing (a foot > {STEP_SPEED} m/s): median {np.median(a['steps']):.0f}, "
              f"p90 {np.percentile(a['steps'], 90):.0f}")
        r = rise(traj.base_height, traj.base_xy, traj.feet_xy, t_stand, traj.valid, traj.dt,
                 RISE_TOP * batch.env.robot.target_base_height)
        print(f"  at the first stand: base height median {np.median(r['height']) * 100:.1f} cm, horizontal base "
              f"speed over the next 0.1 s median {np.median(r['base_speed']):.2f} m/s "
              f"(p90 {np.percentile(r['base_speed'], 90):.2f})")
        print("  distance between the feet after the first stand: " + ", ".join(
            f"{lag:.1f} s {np.median(r[f'width_{lag}']) * 100:.1f} cm" for lag in WIDTH_LAGS) + " (median)")
        reached = np.isfinite(r["t_top"])
        print(f"  base reaches {RISE_TOP:.0%} of its target height within 2 s in {reached.sum()} of {reached.size}; "
              f"median {np.nanmedian(r['t_top']):.2f} s after the first stand")
        for part, label in (("rise", "first stand -> top of the rise"), ("after", "top of the rise -> 2 s")):
            print(f"  {label:>31}: feet travel median {np.median(r['feet_' + part]):5.1f} cm, base travel median "
                  f"{np.median(r['base_' + part]):5.1f} cm")
        curves.append((controller.name, *profile(a["speed"], a["t"], traj.dt)))
    if args.out is not None:
        import plotly.graph_objects as go

        fig = go.Figure()
        for name, grid, med, p90 in curves:
            fig.add_scatter(x=grid, y=med, name=f"{name}: median")
            fig.add_scatter(x=grid, y=p90, name=f"{name}: 90th percentile", line={"dash": "dot"})
        fig.update_layout(title="Summed horizontal speed of both feet around the first stand",
                          xaxis_title="time since the first stand (s)", yaxis_title="foot speed (m/s)")
        write_figure(args.out, fig.to_html(full_html=False, include_plotlyjs="directory"))
        print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
