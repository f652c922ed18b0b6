"""DAgger on the behaviour-cloning warm start (issue 22): the clone acts, the privileged planner labels its states.

    collect(...)  one round: robots reset to the fallen postures in the recording env (rl/bc.py's), each driven for
                  the whole round by one controller drawn per robot: the planner with probability beta, else the
                  clone's deterministic mean action. Every `label_every`-th control step (0, K, 2K, ...) every robot
                  not yet done gets the planner's label at the state the env is in (PredictiveSampler.label: a
                  replan at the true state, warm-started from that robot's last plan if it is recent,
                  PlannerCfg.label_iterations sampling rounds); the observation groups as the env returned them
                  before that step, with the label, become a row. A planner-driven robot executes its label at
                  those steps and `planner.act` at the others. A robot is done once it has stood `hold_steps`
                  without a break (then it holds the default pose, unlabelled), or after `steps`.
    run(...)      `rounds` rounds: collect with the current clone, beta * beta_decay**r, then `refit` (rl/bc.py:
                  the rows join the dataset, the clone is fitted again) gives the next round's clone.

Mixing per robot, not per step: a clone-driven robot runs the clone alone, so its outcome is the clone's own success
on that round (the one success rule, sim/trials.py, over its window), and a planner-driven one runs the planner as it
was tuned to (replans every 2 steps, not plans interrupted by the clone's steps).

Cost: labels x the planner's time per label (PlannerCfg.label_iterations sampling rounds of num_candidates rollouts
of horizon_s, per robot), plus the planner-driven robots' act() replans; at most robots x ceil(steps / label_every)
labels a round. `run` prints the bound before it starts and the measured time per label after every round.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from fallrec.training.rl.policy import DeterministicPolicy
from fallrec.training.rl.policy_io import TRAIN_FORMAT, CheckpointError, read_checkpoint
from fallrec.training.rl.presets import Preset, config_diff, preset_identity, with_added_fields
from fallrec.training.sim.trials import HeldStand, StepTimes, reset_to_postures, run_trials, stand_then_fall, success

Policy = Callable[[torch.Tensor], torch.Tensor]  # obs["policy"] (N, D) -> actions (N, A)


@dataclass
class DaggerCfg:
    rounds: int = 3
    robots: int = 64
    seconds: float = 6.0
    label_every: int = 5      # control steps between the planner's labels
    beta: float = 0.5         # round r (from 0): a robot is planner-driven with probability beta * beta_decay**r
    beta_decay: float = 0.5
    hold_s: float = 1.0
    seed: int = 0

    def validate(self) -> None:
        if self.rounds < 1:
            raise ValueError(f"--rounds must be >= 1, got {self.rounds}")
        if not (0 <= self.beta <= 1 and 0 <= self.beta_decay <= 1):
            raise ValueError(f"--beta and --beta-decay must lie in [0, 1], got {self.beta} and {self.beta_decay}")
        if self.robots < 1 or not self.seconds > 0 or self.label_every < 1 or not self.hold_s >= 0:
            raise ValueError(f"need robots >= 1, seconds > 0, label_every >= 1 and hold >= 0; got {self.robots}, "
                             f"{self.seconds}, {self.label_every}, {self.hold_s}")

    def beta_of(self, round_index: int) -> float:
        return self.beta * self.beta_decay ** round_index


def read_init(path, preset: Preset) -> dict[str, Any]:
    """The checkpoint whose clone drives round 1: a warm start (of `bc fit` or `bc dagger`: iteration 0 and a
    `warm_start` field) of this preset. CheckpointError otherwise."""
    data = read_checkpoint(path, TRAIN_FORMAT)
    if data.get("warm_start") is None or data.get("iteration") != 0:
        raise CheckpointError(f"{path}: --init takes a warm start (bc fit or bc dagger: iteration 0 with a "
                              f"warm_start field), not a trained run's checkpoint (iteration {data.get('iteration')})")
    saved = with_added_fields(data.get("run", {})).get("preset", {})
    diff = config_diff(saved, preset_identity(preset))
    if diff:
        raise CheckpointError(f"{path}: a warm start of preset {saved.get('name')!r}, whose settings differ from "
                              f"{preset.name!r}'s: " + "; ".join(diff[:6]))
    return data


def mean_action(actor) -> Policy:
    """An actor's deterministic mean action, as fallrec-eval runs its exported policy."""
    module = DeterministicPolicy.from_actor(actor)
    return lambda obs: module(obs)[0]


@dataclass
class Rollouts:
    """One round's labelled rows (grouped by robot, in time order) and each robot's outcome."""

    obs: dict[str, np.ndarray]   # group -> (L, *shape) float32: as the env returned it at the labelled step
    labels: np.ndarray           # (L, A) float32: the planner's label() there
    robot: np.ndarray            # (L,) int64: the row's robot
    step: np.ndarray             # (L,) int64: the row's control step
    posture: np.ndarray          # (N,) str: each robot's fallen start
    planner_driven: np.ndarray   # (N,) bool: the planner, not the clone, drove the robot
    success: np.ndarray          # (N,) bool: the one success rule over [0, end)
    ran_to_end: np.ndarray       # (N,) bool: not reset by the env (unstable physics) within its window
    first_stand: np.ndarray      # (N,) int64: first standing step, -1 if none
    end: np.ndarray              # (N,) int64: its window's end (the step its hold completed, or `steps`)
    stats: dict[str, Any] = field(default_factory=dict)  # label count and wall times

    def kept(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The robots whose rows join a dataset (not reset as unstable; each has a label at step 0), the indices
        of their rows, and each such row's rank of its robot among them."""
        n = len(self.end)
        robots = np.flatnonzero(self.ran_to_end & np.isin(np.arange(n), self.robot))
        rank = np.full(n, -1)
        rank[robots] = np.arange(len(robots))
        rows = np.flatnonzero(rank[self.robot] >= 0)
        return robots, rows, rank[self.robot[rows]]

    def summary(self) -> dict[str, Any]:
        clone, planner = ~self.planner_driven, self.planner_driven
        return {"planner_driven": int(planner.sum()), "planner_robots": np.flatnonzero(planner).tolist(),
                "clone_success": f"{int(self.success[clone].sum())}/{int(clone.sum())}",
                "planner_success": f"{int(self.success[planner].sum())}/{int(planner.sum())}",
                "unstable": int((~self.ran_to_end).sum()), **self.stats}


def collect(env, planner, policy: Policy, postures: np.ndarray, steps: int, hold_steps: int, label_every: int,
            beta: float, rng: np.random.Generator, groups: tuple[str, ...]) -> Rollouts:
    """One DAgger round on all env robots, robot i from `postures[i]`; see the module doc."""
    if steps < 1 or hold_steps < 1 or label_every < 1 or not 0 <= beta <= 1:
        raise ValueError(f"need steps, hold_steps, label_every >= 1 and 0 <= beta <= 1; got {steps}, {hold_steps}, "
                         f"{label_every}, {beta}")
    n, num_actions = env.num_envs, env.num_actions
    reset_to_postures(env, list(postures))
    planner.reset()
    driven = rng.random(n) < beta
    held = HeldStand(n, hold_steps)
    rows: list[tuple[np.ndarray, int, dict[str, np.ndarray], np.ndarray]] = []
    wall = {"label_s": 0.0, "act_s": 0.0, "clone_s": 0.0}
    counts = {"labels": 0, "planner_steps": 0, "t": 0}
    times = StepTimes()

    def act(obs):
        t, active = counts["t"], held.active
        counts["t"] += 1
        actions = np.zeros((n, num_actions), np.float32)  # robots done hold the default pose
        start = time.perf_counter()
        with torch.no_grad():
            actions[active] = policy(obs["policy"]).numpy()[active]
        wall["clone_s"] += time.perf_counter() - start
        by_planner = active[driven[active]]
        start = time.perf_counter()
        if t % label_every == 0:
            label = planner.label(active).astype(np.float32)
            wall["label_s"] += time.perf_counter() - start
            counts["labels"] += len(active)
            rows.append((active, t, {g: obs[g].numpy()[active].copy() for g in groups}, label))
            actions[by_planner] = label[driven[active]]
        elif len(by_planner):
            actions[by_planner] = planner.act(by_planner)
            wall["act_s"] += time.perf_counter() - start
            counts["planner_steps"] += len(by_planner)
        return torch.from_numpy(actions)

    t0 = time.perf_counter()
    record = run_trials(env, act, n, steps, lambda t, s, alive: held.update(t, env.standing(s), alive), times)
    end = held.window_end(steps)
    t_stand, _, ran_to_end = stand_then_fall(record, env.criteria, end)
    robot = np.concatenate([r[0] for r in rows])
    step = np.concatenate([np.full(len(r[0]), r[1]) for r in rows])
    order = np.lexsort((step, robot))
    labels = counts["labels"]
    stats = {"labels": labels, "ms_per_label": 1e3 * wall["label_s"] / max(labels, 1),
             "planner_act_robot_steps": counts["planner_steps"], "wall_s": time.perf_counter() - t0, **wall,
             "env_s": times.env_s}
    return Rollouts({g: np.concatenate([r[2][g] for r in rows])[order] for g in groups},
                    np.concatenate([r[3] for r in rows])[order], robot[order], step[order], np.asarray(postures),
                    driven, success(record, env.criteria, end), ran_to_end, t_stand, end, stats)


def run(env, planner, cfg: DaggerCfg, postures: tuple[str, ...], policy: Policy,
        refit: Callable[[Rollouts], tuple[Policy, dict[str, Any]]], groups: tuple[str, ...],
        log: Callable[[str], None]) -> list[dict[str, Any]]:
    """cfg.rounds rounds of collect with the current clone, each followed by refit(rollouts) -> (the next clone,
    what the refit reports); returns the per-round summaries."""
    cfg.validate()
    names = np.array(postures)[np.arange(env.num_envs) % len(postures)]
    steps, hold = max(1, round(cfg.seconds / env.step_dt)), max(1, round(cfg.hold_s / env.step_dt))
    most = env.num_envs * math.ceil(steps / cfg.label_every)
    pc = planner.cfg
    log(f"DAgger: {cfg.rounds} rounds of {env.num_envs} robots for up to {cfg.seconds:g} s, a label every "
        f"{cfg.label_every} steps: at most {most} labels a round, {most * cfg.rounds} in all (a label: "
        f"{pc.label_iterations} sampling rounds of up to {pc.num_candidates} rollouts of {pc.horizon_s:g} s)")
    summaries = []
    for r in range(cfg.rounds):
        beta = cfg.beta_of(r)
        ro = collect(env, planner, policy, names, steps, hold, cfg.label_every, beta,
                     np.random.default_rng([cfg.seed, r]), groups)
        s = {"round": r, "beta": beta, **ro.summary()}
        log(f"round {r + 1}/{cfg.rounds} (beta {beta:.3g}: {s['planner_driven']}/{env.num_envs} robots "
            f"planner-driven): the clone alone got up in {s['clone_success']}, the planner in {s['planner_success']} "
            f"(one success rule), unstable {s['unstable']}; {s['labels']} labels at {s['ms_per_label']:.1f} ms each "
            f"(planner wall: {s['label_s']:.1f} s labelling, {s['act_s']:.1f} s acting, of {s['wall_s']:.1f} s)")
        policy, fitted = refit(ro)
        start, final = fitted["fit_start"], fitted["fit_final"]
        val = (f", validation {start['validation']['action_mse']:.4f} -> {final['validation']['action_mse']:.4f}"
               if final["validation"] else "")
        before, after = fitted["new_rows_before"], fitted["new_rows_after"]  # {} without new rows
        new = (f"action mse on the new rows {before['action_mse']:.4f} (the clone that drove) -> "
               f"{after['action_mse']:.4f} (refit)" if before else "no new rows")
        log(f"  +{fitted['rows_added']} rows -> {fitted['total_rows']} rows; {new}; refit train "
            f"{start['train']['action_mse']:.4f} -> {final['train']['action_mse']:.4f}{val}")
        summaries.append({**s, **fitted})
    return summaries
