"""Predictive sampling (MJPC's simplest planner) for every robot of a FallRecoveryEnv, batched.

    each replan: shift the robot's nominal plan to now -> candidates = nominal, the default pose, and
    nominal + Gaussian knot noise -> one mujoco.rollout call for all robots x candidates, from each robot's
    true full-physics state and its own (randomized) MjModel -> cost -> keep the cheapest as the new nominal.

A plan is a piecewise-linear spline of joint targets (spline.py). The rollouts apply it exactly as the env
will: one target per control step, held over the `decimation` physics substeps, delayed by the robot's action
latency (the env's queued targets fill the first substeps), with the robot's user forces (viewer drag).
So with randomization off the first control steps of the winning rollout are what the env then simulates.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import mujoco
import numpy as np
from mujoco import rollout

from .cost import CostWeights, HorizonFeatures, StandingCost
from .spline import interpolate, shift


@dataclass
class PlannerCfg:
    num_candidates: int = 32          # rollouts per robot per replan while getting up (nominal and default incl.)
    hold_candidates: int = 12         # ... once holding (below): a quiet stand needs fewer
    horizon_s: float = 0.6
    knot_spacing_s: float = 0.1       # must divide the horizon
    noise_rad: float = 0.4            # std of the knot noise (joint-target radians) while getting up
    hold_noise_rad: float = 0.1       # ... blended towards this as the robot stands (the cost's blend)
    # Noisy candidates cycle through these multiples of the std: small steps refine, large ones escape a
    # plan that is stuck (one std alone left robots lying for seconds).
    noise_scales: tuple[float, ...] = (0.5, 1.0, 2.0)
    # A robot that is not standing and whose best cost stopped improving is stuck (kneeling, sitting): its
    # noise grows by `stuck_noise_growth` per replan without a 1 % improvement, up to `stuck_noise_max` times,
    # and drops back to 1 on improvement or once standing.
    stuck_noise_growth: float = 1.2
    stuck_noise_max: float = 4.0
    replan_interval_s: float = 0.04   # a multiple of the env's control step (0.02 s)
    hold_replan_interval_s: float = 0.08  # ... once holding: a quiet stand needs fewer replans
    # Holding = standing blend > 0.5 and calm: a robot that has just arrived, still swaying, keeps the full
    # getting-up search (with the standing test alone, robots toppled right after their first stand).
    hold_max_speed: float = 0.15          # m/s of the base
    hold_max_angular_speed: float = 1.0   # rad/s of the base
    nthread: int = 0                  # 0: the env's own rollout thread pool; n: a pool of n threads
    max_rollouts_per_call: int = 1024  # bounds the memory of one rollout call (outputs are kept per substep)
    label_iterations: int = 2         # planning iterations per teacher label (label())
    seed: int = 0
    cost: CostWeights = field(default_factory=CostWeights)

    @classmethod
    def with_overrides(cls, overrides: dict, seed: int = 0) -> PlannerCfg:
        """A config from field -> value pairs; "cost.NAME" sets a CostWeights field (fallrec-eval --planner-set)."""
        top = {k: v for k, v in overrides.items() if not k.startswith("cost.")}
        cost = {k.removeprefix("cost."): v for k, v in overrides.items() if k.startswith("cost.")}
        return cls(seed=seed, **top, cost=replace(CostWeights(), **cost))

    @property
    def num_knots(self) -> int:
        return int(round(self.horizon_s / self.knot_spacing_s)) + 1

    def validate(self, step_dt: float | None = None) -> None:
        """Raise ValueError for a config no planner can run; with `step_dt`, also against the env's rate."""
        if self.num_candidates < 1 or self.hold_candidates < 1:
            raise ValueError(f"num_candidates and hold_candidates must be >= 1, got {self.num_candidates} and "
                             f"{self.hold_candidates}")
        if not self.horizon_s > 0:
            raise ValueError(f"horizon_s must be > 0, got {self.horizon_s}")
        if not 0 < self.knot_spacing_s <= self.horizon_s:
            raise ValueError(f"knot_spacing_s must lie in (0, horizon_s = {self.horizon_s}], got "
                             f"{self.knot_spacing_s}")
        ratio = self.horizon_s / self.knot_spacing_s
        if abs(ratio - round(ratio)) > 1e-6:
            raise ValueError(f"knot_spacing_s {self.knot_spacing_s} does not divide horizon_s {self.horizon_s}")
        if min(self.noise_rad, self.hold_noise_rad) < 0:
            raise ValueError(f"noise_rad and hold_noise_rad must be >= 0, got {self.noise_rad} and "
                             f"{self.hold_noise_rad}")
        if not self.noise_scales or min(self.noise_scales) < 0:
            raise ValueError(f"noise_scales must be a non-empty tuple of numbers >= 0, got {self.noise_scales}")
        for name in ("replan_interval_s", "hold_replan_interval_s"):
            if not 0 < getattr(self, name) <= self.horizon_s:
                raise ValueError(f"{name} must lie in (0, horizon_s = {self.horizon_s}], got {getattr(self, name)}")
        if not (self.stuck_noise_growth >= 1 and self.stuck_noise_max >= 1):
            raise ValueError(f"stuck_noise_growth and stuck_noise_max must be >= 1, got {self.stuck_noise_growth} "
                             f"and {self.stuck_noise_max}")
        if self.nthread < 0 or self.max_rollouts_per_call < 1 or self.label_iterations < 1:
            raise ValueError("nthread must be >= 0, max_rollouts_per_call and label_iterations >= 1")
        self.cost.validate()
        if step_dt is not None:
            for name in ("replan_interval_s", "hold_replan_interval_s", "horizon_s"):
                steps = getattr(self, name) / step_dt
                if abs(steps - round(steps)) > 1e-6 or round(steps) < 1:
                    raise ValueError(f"{name} {getattr(self, name)} is not a whole number of control steps of "
                                     f"{step_dt} s")


@dataclass
class PlanStats:
    """Cumulative compute of one sampler (wall time includes the numpy around the rollout call)."""

    replans: int = 0          # (robot, sampling round) pairs: label() with 2 iterations counts 2
    rollouts: int = 0
    physics_steps: int = 0
    calls: int = 0            # rollout calls
    wall_s: float = 0.0
    unstable_rollouts: int = 0
    fallbacks: int = 0        # robot-replans where every candidate went unstable (default pose held)

    def as_dict(self) -> dict:
        return dict(self.__dict__)


class PredictiveSampler:
    """One nominal plan per env robot; `act` replans the robots that are due and returns env actions."""

    def __init__(self, env, cfg: PlannerCfg | None = None, cost=None):
        cfg = cfg or PlannerCfg()
        self.env, self.cfg = env, cfg
        cfg.validate(env.step_dt)
        self.robot = env.robot
        # Any callable HorizonFeatures -> (B,) costs will do (tests use trivial objectives).
        self.cost = cost if cost is not None else StandingCost(env.robot, cfg.cost)
        self.rng = np.random.default_rng(cfg.seed)
        self.dec, self.substep_dt, self.step_dt = env.cfg.decimation, env.substep_dt, env.step_dt
        self.horizon_steps = int(round(cfg.horizon_s / self.step_dt))
        self.replan_steps = int(round(cfg.replan_interval_s / self.step_dt))
        self.hold_replan_steps = int(round(cfg.hold_replan_interval_s / self.step_dt))
        self.joint_lo, self.joint_hi = self.robot.joint_range[:, 0], self.robot.joint_range[:, 1]
        n = env.num_envs
        self.nominal = np.tile(self.robot.default_pose, (n, cfg.num_knots, 1))
        self.plan_step = np.full(n, -1, np.int64)  # env episode step the nominal starts at; -1: no plan
        self.last_cost = np.full(n, np.nan)
        self.noise_gain = np.ones(n)  # stuck robots explore wider (PlannerCfg.stuck_noise_*)
        # Full-physics states of each robot's winning rollout, (N, horizon substeps, nstate): what the planner
        # expects the env to do (diagnostics, tests).
        self.best_states = np.zeros((n, self.horizon_steps * self.dec, env.state.shape[1]))
        self.stats = PlanStats()
        if cfg.nthread:
            self._pool, self._datas, self._own_pool = (rollout.Rollout(nthread=cfg.nthread),
                                                       [mujoco.MjData(env.model) for _ in range(cfg.nthread)], True)
        else:  # the env's pool: no second set of threads competing for the same cores
            self._pool, self._datas, self._own_pool = env._rollout, env._datas, False
        self._control_spec = mujoco.mjtState.mjSTATE_CTRL | mujoco.mjtState.mjSTATE_XFRC_APPLIED
        self._nu = env.model.nu

    # ------------------------------------------------------------------------------------------------ API

    def act(self, ids: np.ndarray | None = None) -> np.ndarray:
        """(len(ids), num_actions) env actions for this control step; replans robots whose plan is due."""
        ids = self._ids(ids)
        k = self._steps_into_plan(ids)
        interval = np.where(self._holding(ids), self.hold_replan_steps, self.replan_steps)
        due = (k < 0) | (k >= interval)
        if due.any():
            self._replan(ids[due], k[due], iterations=1)
            k[due] = 0
        return self._actions(ids, k)

    def label(self, ids: np.ndarray | None = None, iterations: int | None = None) -> np.ndarray:
        """Teacher labels for DAgger: the planner's action at each robot's current true state, in the policy's
        action parameterisation, (len(ids), num_actions). Always replans (warm-started from that robot's last
        plan when it is recent) with `iterations` rounds of sampling at the same state."""
        ids = self._ids(ids)
        self._replan(ids, self._steps_into_plan(ids), iterations or self.cfg.label_iterations)
        return self._actions(ids, np.zeros(len(ids), np.int64))

    def reset(self, ids: np.ndarray | None = None) -> None:
        """Forget the plans of robots `ids` (the next act starts from the targets the env applies now)."""
        self.plan_step[self._ids(ids)] = -1

    def close(self) -> None:
        if self._own_pool:
            self._pool.close()

    # -------------------------------------------------------------------------------------------- planning

    def _ids(self, ids) -> np.ndarray:
        return np.arange(self.env.num_envs) if ids is None else np.atleast_1d(np.asarray(ids, dtype=np.int64))

    def _steps_into_plan(self, ids: np.ndarray) -> np.ndarray:
        """Control steps since each robot's plan began; -1 without a usable plan. An env reset or set_pose
        restarts the episode clock, which invalidates the plan by itself."""
        k = self.env.episode_length_buf.numpy()[ids] - self.plan_step[ids]
        return np.where((self.plan_step[ids] < 0) | (k < 0) | (k >= self.horizon_steps), -1, k)

    def _targets(self, knots: np.ndarray, k: np.ndarray | int) -> np.ndarray:
        return np.clip(interpolate(knots, self.cfg.knot_spacing_s, np.reshape(k, (-1, 1)) * self.step_dt)[:, 0],
                       self.joint_lo, self.joint_hi)

    def _actions(self, ids: np.ndarray, k: np.ndarray) -> np.ndarray:
        """Inverse of env._joint_targets: the action whose (clipped) target is the plan's target now."""
        targets = self._targets(self.nominal[ids], k)
        a_cfg = self.env.cfg.action
        base = self.robot.default_pose if a_cfg.mode == "default_offset" else self.env.snapshot.q[ids]
        return np.clip((targets - base) / a_cfg.scale, -a_cfg.clip, a_cfg.clip)

    def _replan(self, ids: np.ndarray, k: np.ndarray, iterations: int) -> None:
        """Warm start (time-shifted old plan, or the targets the env holds now), then sampling rounds."""
        fresh = k < 0
        if (~fresh).any():
            self.nominal[ids[~fresh]] = shift(self.nominal[ids[~fresh]], self.cfg.knot_spacing_s,
                                              k[~fresh] * self.step_dt)
        if fresh.any():  # a new episode: nothing learned about the old one carries over
            self.nominal[ids[fresh]] = self.env.action_delay.targets[0, ids[fresh]][:, None, :]
            self.last_cost[ids[fresh]], self.noise_gain[ids[fresh]] = np.nan, 1.0
        for _ in range(iterations):
            for chunk in self._chunks(ids):
                self._sample_round(chunk)
        self.plan_step[ids] = self.env.episode_length_buf.numpy()[ids]

    def _chunks(self, ids: np.ndarray) -> list[np.ndarray]:
        per_call = max(1, self.cfg.max_rollouts_per_call // self.cfg.num_candidates)
        return [ids[i:i + per_call] for i in range(0, len(ids), per_call)]

    def _blend(self, ids: np.ndarray) -> np.ndarray:
        """How close to standing each robot is now, in [0, 1] (the cost's standing blend; 0 for objectives
        without one)."""
        if not hasattr(self.cost, "blend"):
            return np.zeros(len(ids))
        s = self.env.snapshot
        return self.cost.blend(s.base_height[ids], s.uprightness[ids])

    def _calm(self, ids: np.ndarray) -> np.ndarray:
        s, cfg = self.env.snapshot, self.cfg
        return (np.linalg.norm(s.base_linvel[ids], axis=1) < cfg.hold_max_speed) \
            & (np.linalg.norm(s.gyro[ids], axis=1) < cfg.hold_max_angular_speed)

    def _holding(self, ids: np.ndarray) -> np.ndarray:
        """Robots standing quietly: they get the cheap search (fewer candidates, less noise, rarer replans)."""
        return (self._blend(ids) > 0.5) & self._calm(ids)

    def _search(self, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Candidates per robot (holding or getting up) and knot-noise std per robot. The std follows the
        standing blend, calm or not: a robot that arrives swaying needs many candidates, but small changes to
        its plan (the getting-up noise on a standing robot made it flail and topple)."""
        cfg, blend = self.cfg, self._blend(ids)
        counts = np.where(self._holding(ids), cfg.hold_candidates, cfg.num_candidates)
        return counts, (1.0 - blend) * cfg.noise_rad * self.noise_gain[ids] + blend * cfg.hold_noise_rad

    def _candidates(self, ids: np.ndarray, counts: np.ndarray, sigma: np.ndarray) -> np.ndarray:
        """(sum(counts), M, J) knots: per robot [nominal, default pose, nominal + noise, ...]."""
        rows = np.repeat(np.arange(len(ids)), counts)
        first = np.concatenate([[0], np.cumsum(counts)[:-1]])
        slot = np.arange(len(rows)) - first[rows]  # candidate index within its robot
        knots = self.nominal[ids][rows].copy()
        knots[slot == 1] = self.robot.default_pose
        noisy = slot >= 2
        scales = np.asarray(self.cfg.noise_scales)[(slot[noisy] - 2) % len(self.cfg.noise_scales)]
        knots[noisy] += self.rng.standard_normal(knots[noisy].shape) * (sigma[rows[noisy]] * scales)[:, None, None]
        return np.clip(knots, self.joint_lo, self.joint_hi)

    def _update_noise_gain(self, ids: np.ndarray, new_cost: np.ndarray) -> None:
        cfg = self.cfg
        improved = ~(new_cost >= 0.99 * self.last_cost[ids])  # NaN (no previous plan) counts as improved
        grown = np.minimum(self.noise_gain[ids] * cfg.stuck_noise_growth, cfg.stuck_noise_max)
        self.noise_gain[ids] = np.where(improved | (self._blend(ids) > 0.5), 1.0, grown)

    def _substep_controls(self, ids: np.ndarray, rows: np.ndarray, targets: np.ndarray) -> np.ndarray:
        """(B, H * decimation, nu + 6 nbody) rollout controls: the env's action latency and user forces."""
        env, dec, h = self.env, self.dec, self.horizon_steps
        queued = env.action_delay.targets[[1, 0]][:, ids[rows]].transpose(1, 0, 2)  # older first
        timeline = np.concatenate([queued, targets], axis=1)                         # (B, 2 + H, J)
        sub = np.arange(h * dec)
        delay = env.action_delay.delay[ids[rows]][:, None]
        # As ActionDelay.push: substep j of step k applies step k - ceil((d - j) / dec) (lag 0..2).
        lag = np.clip(-((sub[None, :] % dec - delay) // dec), 0, env.action_delay.max_lag)
        control = np.empty((len(rows), h * dec, self._nu + 6 * env.model.nbody))
        control[:, :, :self._nu] = np.take_along_axis(timeline, (sub[None, :] // dec - lag + 2)[..., None], axis=1)
        control[:, :, self._nu:] = env.body_force[ids[rows]].reshape(len(rows), 1, -1)
        return control

    def _sample_round(self, ids: np.ndarray) -> None:
        t0 = time.perf_counter()
        env, h, dec = self.env, self.horizon_steps, self.dec
        counts, sigma = self._search(ids)
        rows = np.repeat(np.arange(len(ids)), counts)
        knots = self._candidates(ids, counts, sigma)
        targets = np.clip(interpolate(knots, self.cfg.knot_spacing_s, np.arange(h) * self.step_dt),
                          self.joint_lo, self.joint_hi)
        control = self._substep_controls(ids, rows, targets)
        b, nsub = len(rows), h * dec
        initial = np.ascontiguousarray(env.state[ids[rows]])
        state = np.empty((b, nsub, initial.shape[1]))
        sensors = np.empty((b, nsub, env.model.nsensordata))
        self._pool.rollout([env.models[i] for i in ids[rows]], self._datas, initial, control,
                           control_spec=self._control_spec, nstep=nsub, state=state, sensordata=sensors,
                           skip_checks=True)
        bad = self._unstable(initial, state, sensors)
        at_steps = np.nan_to_num(sensors[:, dec - 1::dec])  # end of each control step
        features = HorizonFeatures.from_sensors(at_steps, env.layout, env.ground_normal[ids[rows]], targets)
        cost = np.where(bad, np.inf, np.nan_to_num(self.cost(features), nan=np.inf))
        best = self._keep_best(ids, rows, knots, cost)
        self.best_states[ids] = state[best]
        st = self.stats
        st.replans += len(ids)
        st.rollouts += b
        st.physics_steps += b * nsub
        st.calls += 1
        st.unstable_rollouts += int(bad.sum())
        st.wall_s += time.perf_counter() - t0

    def _unstable(self, initial: np.ndarray, state: np.ndarray, sensors: np.ndarray) -> np.ndarray:
        """As env._find_unstable: non-finite, exploding joint speeds, or MuJoCo's own reset (the clock of a
        rollout MuJoCo reset mid-way restarted, so it did not advance the whole horizon)."""
        env, nsub = self.env, state.shape[1]
        advanced = state[:, -1, 0] - initial[:, 0]
        bad = ~(advanced > (nsub - 0.5) * self.substep_dt)
        bad |= ~np.isfinite(state).all((1, 2)) | ~np.isfinite(sensors).all((1, 2))
        bad |= (np.abs(state[:, :, env._qvel]) > env.cfg.unstable_qvel).any((1, 2))
        return bad

    def _keep_best(self, ids: np.ndarray, rows: np.ndarray, knots: np.ndarray, cost: np.ndarray) -> np.ndarray:
        """Cheapest finite candidate per robot (returned: its index); a robot whose every candidate went unstable
        holds the default pose (its old plan is among the unstable ones, so it is no safer)."""
        order = np.lexsort((cost, rows))               # by robot, then by cost
        first = np.searchsorted(rows[order], np.arange(len(ids)))
        best = order[first]
        ok = np.isfinite(cost[best])
        self.nominal[ids[ok]] = knots[best[ok]]
        self.nominal[ids[~ok]] = self.robot.default_pose
        self._update_noise_gain(ids, cost[best])
        self.last_cost[ids] = cost[best]
        self.stats.fallbacks += int((~ok).sum())
        return best
