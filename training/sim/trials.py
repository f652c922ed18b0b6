"""Trials outside training, done one way: the success rule and the trial loop.

    StandCriteria (from the robot description)  standing / fallen of a base height and uprightness
    success(record, crit)                        stood, never fallen afterwards, ran to the end (not unstable)
    reset_to_postures + run_trials              robots to their start postures, then controller -> env.step
    HeldStand                                    run_trials' early end once every robot has held a stand

Evaluation (training/eval/rollout.py), the planner bench (training/planner/bench.py), the viewer's stress test
(app/stress.py) and the README picture tool (tools/getup_sequence.py) run and judge their trials with these, on
an env built from `config.TRIAL_ENV`. It lives in sim, the lowest room: the planner bench needs it and the
planner may not import eval.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class StandCriteria:
    """Thresholds that turn base height and torso uprightness into "standing" and "fallen".

    standing: base_height >= stand_base_height and uprightness (-g_z of the base) >= stand_uprightness.
    fallen:   base_height < fallen_base_height, the robot's get-up stage-II height (stage I: body back on the
              ground). Training's `TerminationCfg.cut_base_height` (0.2 m) is another, higher line: see there.
    """

    stand_base_height: float
    stand_uprightness: float
    fallen_base_height: float

    @classmethod
    def from_robot(cls, robot) -> StandCriteria:
        return cls(robot.stand_base_height, robot.stand_uprightness, robot.stage2_base_height)

    def standing(self, base_height: np.ndarray, uprightness: np.ndarray) -> np.ndarray:
        return (base_height >= self.stand_base_height) & (uprightness >= self.stand_uprightness)

    def fallen(self, base_height: np.ndarray) -> np.ndarray:
        return base_height < self.fallen_base_height


@dataclass
class TrialRecord:
    """Per-policy-step base height and uprightness of N trials, and which steps still belong to them."""

    base_height: np.ndarray   # (N, T) m, above the robot's own ground
    uprightness: np.ndarray   # (N, T) -g_z of the base (1 = upright)
    valid: np.ndarray         # (N, T) bool: False from the step the env reset the robot (unstable physics)
    dt: float                 # policy step, s


def first_true(mask: np.ndarray) -> np.ndarray:
    """Index of the first True along the last axis, -1 where there is none."""
    idx = np.argmax(mask, axis=-1)
    return np.where(mask.any(axis=-1), idx, -1)


def after(index: np.ndarray, num_steps: int) -> np.ndarray:
    """(N, T) mask of steps strictly after `index` (all False where index is -1)."""
    t = np.arange(num_steps)
    return (index[:, None] >= 0) & (t[None, :] > index[:, None])


def stand_then_fall(rec: TrialRecord, crit: StandCriteria, window_end: np.ndarray | None = None
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per trial within its window [0, window_end) (default: every step): first standing step (-1 if none),
    whether it was fallen at any later step, and whether it ran to the window's end (not reset as unstable)."""
    n, t = rec.base_height.shape
    end = np.full(n, t) if window_end is None else np.asarray(window_end)
    in_window = np.arange(t)[None, :] < end[:, None]
    t_stand = first_true(crit.standing(rec.base_height, rec.uprightness) & rec.valid & in_window)
    fell = (crit.fallen(rec.base_height) & after(t_stand, t) & in_window).any(axis=1)
    ran_to_end = rec.valid[np.arange(n), np.clip(end - 1, 0, t - 1)]
    return t_stand, fell, ran_to_end


def success(rec: TrialRecord, crit: StandCriteria, window_end: np.ndarray | None = None) -> np.ndarray:
    """S, the one success rule: reached standing and was never fallen afterwards, up to the end of the trial's
    window, which it ran to (a trial the env reset as unstable failed). A dip below standing that stays above
    the fallen height is not a fall."""
    t_stand, fell, ran_to_end = stand_then_fall(rec, crit, window_end)
    return (t_stand >= 0) & ~fell & ran_to_end


def first_stand_s(t_stand: np.ndarray, dt: float) -> np.ndarray:
    """Time of the first stand, (t_stand + 1) * dt (after that many control steps); NaN where t_stand is -1."""
    return np.where(t_stand >= 0, (t_stand + 1) * dt, np.nan)


@dataclass
class StepTimes:
    """Wall time of the trial loop, split into the controller and the env's step."""

    act_s: float = 0.0
    env_s: float = 0.0
    steps: int = 0
    robot_steps: int = 0      # steps x trials


def reset_to_postures(env, postures: Sequence[str]) -> None:
    """Robot i starts trial i from `postures[i]` (the env's pose bank); one reset per posture, in order of first
    appearance, so the env's random draws depend only on the list."""
    names = np.asarray(postures)
    for p in dict.fromkeys(postures):
        env.reset_envs(np.flatnonzero(names == p), posture=p)


def run_trials(env, act: Callable, n: int, steps: int, on_step: Callable | None = None,
               times: StepTimes | None = None) -> TrialRecord:
    """`steps` control steps of the env from its current state: actions = act(observations), then env.step.
    The first n robots are the trials (the rest, spares, are stepped and ignored). A robot the env ends (on a
    trial env only an unstable one: no timeouts, no fall cut) has left its trial from that step on.
    on_step(t, snapshot, alive) runs after every step; if it returns True the trials end there (the record's
    later steps stay invalid)."""
    height, upright = np.zeros((n, steps), np.float32), np.zeros((n, steps), np.float32)
    valid = np.zeros((n, steps), bool)
    alive = np.ones(n, bool)
    times = times if times is not None else StepTimes()
    obs = env.get_observations()
    for t in range(steps):
        t0 = time.perf_counter()
        actions = act(obs)
        t1 = time.perf_counter()
        obs, _, dones, _ = env.step(actions)
        times.act_s += t1 - t0
        times.env_s += time.perf_counter() - t1
        times.steps += 1
        times.robot_steps += n
        alive &= ~dones.numpy()[:n]
        s = env.snapshot
        valid[:, t] = alive
        height[:, t], upright[:, t] = s.base_height[:n], s.uprightness[:n]
        if on_step is not None and on_step(t, s, alive):
            break
    return TrialRecord(height, upright, valid, env.step_dt)


class HeldStand:
    """Which of n robots have stood `hold` control steps without a break: the end of a recorded get-up
    (rl/bc.py's planner recordings, rl/dagger.py's rounds). `done[i]` is the step after the one that completed
    robot i's hold, -1 before; `update` as run_trials' on_step says whether every robot is done or out."""

    def __init__(self, n: int, hold: int):
        self.hold = hold
        self.run = np.zeros(n, np.int64)     # control steps standing without a break
        self.done = np.full(n, -1)
        self.alive = np.ones(n, bool)        # not ended by the env (unstable physics) so far

    @property
    def active(self) -> np.ndarray:
        """Indices of the robots still getting up: not done, not out."""
        return np.flatnonzero((self.done < 0) & self.alive)

    def update(self, t: int, standing: np.ndarray, alive: np.ndarray) -> bool:
        self.alive = alive.copy()
        self.run = np.where(standing & alive, self.run + 1, 0)
        self.done[(self.done < 0) & (self.run >= self.hold)] = t + 1
        return not len(self.active)

    def window_end(self, steps: int) -> np.ndarray:
        """Each robot's window for the success rule: its hold's end, or all `steps`."""
        return np.where(self.done > 0, self.done, steps)
