"""The trainer's check: the mean policy on a fixed set of unassisted trials, every K iterations.

The probe slice (`Train/unassisted_success`) runs the real task with the *sampled* actions of the policy being
trained, so it reads far below what `fallrec-eval` measures for the same checkpoint (the mean policy): 34 % against
55.75 % at iteration 2900 of runs/bc-warmstart. A check runs what fallrec-eval runs, smaller: the same trial env
(config.trial_env_cfg: no assist force, no training pushes, no episode cut, flat ground, the training
randomization at full range), the deterministic actor, the one success rule (sim/trials.py), the four fallen
postures in turn. Its trials are the same at every check (one seed, re-seeded each time), so two checks of one
run differ by the policy alone. Its seed is none of fallrec-eval's (selection 11, report 0), so a recipe that
ends phases on checks selects nothing on the trials that judge it.

Logged as `Check/success`, `Check/never_stood`, `Check/fell_after_standing`, `Check/success_<posture>` (a policy
that gets up from one side better than from the other shows here) and `Perf/check_time`; recipes end phases on it
(recipe.EndCondition `check_success`, `check_plateau`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from fallrec.training.sim.config import trial_env_cfg
from fallrec.training.sim.trials import reset_to_postures, run_trials, stand_then_fall, success

POSTURES = ("supine", "prone", "left", "right")


@dataclass(frozen=True)
class CheckCfg:
    """How often and on how many trials the trainer checks the mean policy (recipe TOML: `check = {...}`)."""

    every: int = 100        # iterations between checks (a check runs after iterations every, 2 every, ...)
    trials: int = 256       # robots, one trial each: ~±3 points at 50 %, ~±1.8 at 90 %
    seconds: float = 10.0   # trial length, fallrec-eval's default
    seed: int = 101
    # dotted EnvCfg overrides on top of the trial env, e.g. {"terrain.slope_fraction": 1.0, "terrain.slope_deg":
    # (15.0, 15.0)} for a check on 15 deg slopes
    env: dict[str, Any] = field(default_factory=dict)

    def validate(self, where: str = "check") -> None:
        if not isinstance(self.every, int) or self.every < 1:
            raise ValueError(f"{where}: every must be a positive integer, got {self.every!r}")
        if not isinstance(self.trials, int) or self.trials < len(POSTURES):
            raise ValueError(f"{where}: trials must be an integer >= {len(POSTURES)}, got {self.trials!r}")
        if not 0.0 < self.seconds <= 60.0:
            raise ValueError(f"{where}: seconds must be in (0, 60], got {self.seconds!r}")
        trial_env_cfg({}, self.env_overrides(1)).validate()  # an unknown or out-of-range field fails here

    def env_overrides(self, nthread: int) -> dict[str, Any]:
        return {"nthread": nthread, **self.env}


@dataclass(frozen=True)
class CheckResult:
    iteration: int
    success: float              # fraction of the trials
    never_stood: float
    fell_after_standing: float
    unstable: float
    seconds: float              # wall time of the check
    by_posture: dict[str, float] = field(default_factory=dict)  # success of each start posture's trials

    def line(self, trials: int) -> str:
        postures = " / ".join(f"{name} {100 * value:.0f}" for name, value in self.by_posture.items())
        return (f"check at it {self.iteration}: {100 * self.success:.1f} % of {trials} trials (never stood "
                f"{100 * self.never_stood:.1f} %, fell after standing {100 * self.fell_after_standing:.1f} %"
                + (f"; {postures} %" if postures else "") + f"), {self.seconds:.1f} s")


class Check:
    """Runs checks for one trainer: the trial env is built at the first check and reused (re-seeded)."""

    def __init__(self, cfg: CheckCfg, metadata: dict, nthread: int) -> None:
        cfg.validate()
        self.cfg, self.metadata, self.nthread = cfg, metadata, nthread
        self.env = None

    def _env(self):
        if self.env is None:
            from fallrec.training.sim.env import FallRecoveryEnv

            env_cfg = trial_env_cfg(self.metadata, self.cfg.env_overrides(self.nthread))
            self.env = FallRecoveryEnv(env_cfg, num_envs=self.cfg.trials, seed=self.cfg.seed)
        return self.env

    def run(self, policy: torch.nn.Module, iteration: int) -> CheckResult:
        """`policy`: raw history (N, D) -> (actions, ...), e.g. DeterministicPolicy.from_actor(actor)."""
        start = time.perf_counter()
        cfg, env = self.cfg, self._env()
        env.rng = np.random.default_rng(cfg.seed)  # the same trials at every check
        n = cfg.trials
        postures = np.array([POSTURES[i % len(POSTURES)] for i in range(n)])
        reset_to_postures(env, list(postures))

        def act(obs):
            with torch.inference_mode():
                return policy(obs["policy"])[0]

        rec = run_trials(env, act, n, round(cfg.seconds / env.step_dt))
        t_stand, fell, ran_to_end = stand_then_fall(rec, env.criteria)
        stood, won = t_stand >= 0, success(rec, env.criteria)
        by_posture = {name: float(np.mean(won[postures == name])) for name in POSTURES}
        return CheckResult(iteration, float(np.mean(won)), float(np.mean(~stood)), float(np.mean(stood & fell)),
                           float(np.mean(~ran_to_end)), time.perf_counter() - start, by_posture)

    def close(self) -> None:
        if self.env is not None:
            self.env.close()
            self.env = None
