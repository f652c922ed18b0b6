"""Evaluation trials on FallRecoveryEnv: controllers, batches of trials, per-step recording and pushes.

One env of `batch_size` robots is built per checkpoint and re-reset for every batch. Its random generator is
re-seeded per batch, so every checkpoint meets the same initial poses, randomization and terrain (paired
comparison). The training-time helpers are switched off: no assistive force, no random pushes.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from fallrec.training.sim.trials import StepTimes, reset_to_postures, run_trials

from .conditions import trial_conditions
from .config import BASELINES, EvalCfg, EvalError
from .metrics import Trajectory, trial_metrics, trial_outcomes
from .report import CheckpointResult, PushStats


@dataclass
class Controller:
    """A loaded policy, or a no-network baseline ('limp': zero torque, 'hold': PD at the default pose,
    'planner': predictive sampling on the true simulator state, bound to the eval env by `bind`)."""

    name: str
    source: str
    kind: str                      # "policy", "limp", "hold" or "planner"
    policy: object | None = None   # InferencePolicy
    metadata: dict = field(default_factory=dict)
    planner: object | None = None  # PredictiveSampler, once bound to an env

    def bind(self, env, seed: int, planner_overrides: dict | None = None) -> None:
        """Attach per-env state: the planner samples on this env's robots (its models, states, latency)."""
        if self.kind == "planner":
            from fallrec.training.planner import PlannerCfg, PredictiveSampler

            try:
                self.planner = PredictiveSampler(env, PlannerCfg.with_overrides(planner_overrides or {}, seed))
            except ValueError as err:  # a knob that does not fit this env's control rate
                if not planner_overrides:
                    raise
                raise EvalError(f"--planner-set: {err}") from None

    def new_trials(self) -> None:
        if self.planner is not None:
            self.planner.reset()

    def act(self, obs, env, n: int) -> tuple[torch.Tensor, np.ndarray | None]:
        """Actions of all env robots (the first n are trials; spares of a short last batch get zeros)."""
        if self.planner is not None:
            a = np.zeros((env.num_envs, env.num_actions))
            a[:n] = self.planner.act(np.arange(n))
            return torch.from_numpy(a), None
        if self.policy is None:  # a zero action targets the default pose (limp also has its motors off)
            return torch.zeros(env.num_envs, env.num_actions), None
        out = self.policy.act(obs["policy"])
        gates = None if out.gate_weights is None else out.gate_weights.numpy().astype(np.float32)
        return out.actions, gates


def compute_summary(times: StepTimes, step_dt: float, controller: Controller) -> dict:
    """Wall time of the controller alone (not the physics of the trial), per control step."""
    per_robot_s = times.act_s / max(times.robot_steps, 1)
    out = {"control_ms_per_step": 1e3 * times.act_s / max(times.steps, 1),
           "robots_per_step": times.robot_steps / max(times.steps, 1),
           "control_ms_per_robot_step": 1e3 * per_robot_s,
           "realtime_factor_per_robot": step_dt / per_robot_s if per_robot_s > 0 else None}
    if controller.planner is not None:
        out["planner"] = controller.planner.stats.as_dict()
        out["planner_cfg"] = asdict(controller.planner.cfg)
    return out


def _label(source: str, metadata: dict) -> str:
    """Row name: the baseline, else the checkpoint's preset, else its folder (runs/<name>/policy.pt)."""
    if source in BASELINES:
        return source
    preset = metadata.get("preset")
    if isinstance(preset, str) and preset:
        return preset
    path = Path(source)
    return path.parent.name if path.stem == "policy" and path.parent.name else path.stem


def _load_policy(src: str):
    """An inference checkpoint (policy.pt), or a training checkpoint (model_<it>.pt) exported on the fly the
    way `fallrec-train --export` writes it. Returns (policy, row label)."""
    import tempfile

    from fallrec.training.rl.policy_io import POLICY_FORMAT, TRAIN_FORMAT, load_policy, read_checkpoint

    if read_checkpoint(src, (POLICY_FORMAT, TRAIN_FORMAT))["format"] != TRAIN_FORMAT:
        policy = load_policy(src)
        return policy, _label(src, policy.metadata)
    from fallrec.training.rl.export import export_checkpoint

    with tempfile.TemporaryDirectory() as tmp:
        policy = load_policy(export_checkpoint(src, tmp))
    averaged = policy.metadata.get("averaged_from")
    at = f"avg{min(averaged)}-{max(averaged)}x{len(averaged)}" if averaged else policy.metadata["iteration"]
    return policy, f"{_label(src, policy.metadata)}@{at}"


def load_controllers(sources: list[str]) -> list[Controller]:
    """Load every checkpoint up front, so a bad path fails before any simulation."""
    from fallrec.training.rl.policy_io import CheckpointError

    out = []
    for src in sources:
        if src in BASELINES:
            out.append(Controller(src, src, src))
            continue
        try:
            policy, label = _load_policy(src)
        except CheckpointError as err:
            raise EvalError(f"--checkpoint: {err}") from None
        out.append(Controller(label, src, "policy", policy, dict(policy.metadata)))
        check_compatible(out[-1])
    names = [c.name for c in out]
    for c in out:  # the same label twice (two runs of one preset): add the path
        if names.count(c.name) > 1:
            c.name = f"{c.name} ({c.source})"
    return out


BASELINE_DESCRIPTIONS = {"limp": "motors off, zero torque", "hold": "PD hold of the default pose",
                         "planner": "predictive-sampling MPC (privileged)"}


def table_group(c: Controller) -> tuple[str, str]:
    """Table III section and description: presets '<base>/<ablation>' are ablations, '<base>/<route>' training
    routes, the rest baselines."""
    from fallrec.training.rl.presets import ABLATIONS, ROUTES

    if c.kind in BASELINE_DESCRIPTIONS:
        return "Baselines", BASELINE_DESCRIPTIONS[c.kind]
    ablation = str(c.metadata.get("preset", "")).rpartition("/")[2]
    if ablation in ABLATIONS:
        return "Ablations", ABLATIONS[ablation][0]
    if ablation in ROUTES:
        return "Training routes", ROUTES[ablation][0]
    return "Baselines", ""


def check_compatible(c: Controller) -> None:
    """The eval env must be the one the policy was trained for: robot, joints, action mapping, control rate."""
    from fallrec.training.sim.config import EnvCfg
    from fallrec.training.sim.robot import RobotDescriptionError, load_robot, physics_timestep

    meta = c.metadata
    try:
        robot = load_robot(meta.get("robot", EnvCfg().robot))
    except RobotDescriptionError as err:
        raise EvalError(f"--checkpoint {c.source}: {err}") from None
    if "joint_names" in meta and tuple(meta["joint_names"]) != robot.joint_names:
        raise EvalError(f"--checkpoint {c.source}: trained for joints {meta['joint_names']}, robot "
                        f"{robot.name} has {list(robot.joint_names)}")
    if "action_mode" in meta and meta["action_mode"] not in ("default_offset", "current_offset"):
        raise EvalError(f"--checkpoint {c.source}: unknown action_mode {meta['action_mode']!r}")
    step_dt = physics_timestep(robot.name) * EnvCfg().decimation
    if "policy_dt" in meta and abs(meta["policy_dt"] - step_dt) > 1e-9:
        raise EvalError(f"--checkpoint {c.source}: trained at {meta['policy_dt']} s per step, the env runs "
                        f"{step_dt} s")


def batch_sizes(trials: int, max_batch: int) -> list[int]:
    """Near-equal batches of at most max_batch trials (4000 by 1000 -> four of 1000)."""
    n = math.ceil(trials / max_batch)
    return [trials // n + (1 if i < trials % n else 0) for i in range(n)]


def trial_postures(trials: int, num_postures: int) -> np.ndarray:
    """Posture index of each trial, spread evenly (counts differ by at most one), interleaved so every batch
    holds every posture."""
    return np.arange(trials) % num_postures


def env_cfg_for(cfg: EvalCfg, metadata: dict):
    """EnvCfg of the evaluation: a trial env for the checkpoint's robot and action mapping (config.trial_env_cfg;
    pushes are ours, --push-mps) with the CLI's conditions."""
    from fallrec.training.sim.config import trial_env_cfg

    overrides = {"nthread": cfg.threads, "randomization.enabled": cfg.randomize}
    if cfg.slope_deg:
        overrides |= {"terrain.slope_fraction": 1.0, "terrain.slope_deg": cfg.slope_deg}
    return trial_env_cfg(metadata, overrides)


class PushState:
    """Per-robot push bookkeeping inside one batch."""

    def __init__(self, n: int, steps: int):
        self.stand_run = np.zeros(n, np.int64)    # consecutive standing steps
        self.pushed_at = np.full(n, -1)           # step of the open push, -1 if none
        self.knocked = np.zeros(n, bool)          # the open push put the robot below the fall height
        self.first_push = np.full(n, steps)       # end of the success window
        self.applied = np.zeros(n, np.int64)
        self.recovered = np.zeros(n, np.int64)
        self.knocked_down = np.zeros(n, np.int64)


def _update_pushes(ps: PushState, t: int, num_steps: int, stood: np.ndarray, fallen: np.ndarray,
                   alive: np.ndarray, cfg: EvalCfg, dt: float, env, rng: np.random.Generator) -> None:
    """Close finished recovery windows, then push robots that have stood `push_settle_s` and whose window
    fits in the episode. A push happens between step t and t + 1."""
    settle, window = round(cfg.push_settle_s / dt), round(cfg.push_window_s / dt)
    ps.stand_run = np.where(stood, ps.stand_run + 1, 0)
    open_ = ps.pushed_at >= 0
    ps.knocked |= open_ & fallen
    closing = open_ & ((t - ps.pushed_at >= window) | ~alive)
    ps.applied += closing
    ps.recovered += closing & stood & alive
    ps.knocked_down += closing & ps.knocked
    ps.pushed_at[closing], ps.knocked[closing] = -1, False
    due = alive & (ps.pushed_at < 0) & (ps.stand_run >= settle) & (t + window < num_steps)
    if due.any():
        ids = np.flatnonzero(due)
        angle = rng.uniform(-np.pi, np.pi, len(ids))
        env.push(ids, cfg.push_mps * np.column_stack([np.cos(angle), np.sin(angle)]))
        ps.pushed_at[ids] = t
        ps.first_push[ids] = np.minimum(ps.first_push[ids], t + 1)


def _set_trial_conditions(env, ids: np.ndarray, postures: list[str], trial_posture: np.ndarray,
                          controller: Controller, cfg: EvalCfg, rng: np.random.Generator) -> None:
    """Reset each robot to its trial's posture, then apply the CLI's friction / payload and the baseline."""
    reset_to_postures(env, [postures[k] for k in trial_posture])
    overrides: dict[str, np.ndarray] = {}
    if cfg.friction:
        overrides["friction"] = rng.uniform(*cfg.friction, len(ids))
    if cfg.payload_kg:
        overrides["base_mass_delta"] = rng.uniform(*cfg.payload_kg, len(ids))
    if controller.kind == "limp":
        overrides["motor_strength"] = np.zeros(len(ids))  # scales Kp, Kd and the torque limit to zero
    if overrides:
        env.set_randomization(ids, **overrides)


def run_batch(env, controller: Controller, cfg: EvalCfg, postures: tuple[str, ...], trial_posture: np.ndarray,
              rng: np.random.Generator, progress=None, times: StepTimes | None = None
              ) -> tuple[Trajectory, np.ndarray, PushState | None, dict[str, np.ndarray]]:
    """Run one batch of len(trial_posture) trials; returns their trajectory, success-window ends, pushes and
    ground conditions (conditions.trial_conditions, from the start state)."""
    n, dt = len(trial_posture), env.step_dt
    steps = round(cfg.episode_seconds / dt)
    ids = np.arange(n)
    _set_trial_conditions(env, ids, list(postures), trial_posture, controller, cfg, rng)
    s, p = env.snapshot, env.params
    conditions = trial_conditions(p.friction[:n], p.slope[:n], p.heading[:n], s.head_pos[:n], s.left_foot_pos[:n],
                                  s.right_foot_pos[:n], s.base_quat[:n])
    if env.num_envs > n:  # spare robots of a short last batch: simulated, ignored
        env.reset_envs(np.arange(n, env.num_envs), posture=postures[0])
    j = env.num_actions
    rec = {k: np.zeros((n, steps, j), np.float32) for k in ("q", "dq", "tau")}
    feet = np.zeros((n, steps, 2, 2), np.float32)
    base_xy = np.zeros((n, steps, 2), np.float32)
    gates: list = [None, None]  # [the last step's gate weights, (n, steps, E) once a gate exists]
    crit = env.criteria
    pushes = PushState(n, steps) if cfg.push_mps else None
    controller.new_trials()

    def act(obs):
        actions, gates[0] = controller.act(obs, env, n)
        return actions

    def record(t: int, s, alive: np.ndarray) -> None:
        rec["q"][:, t], rec["dq"][:, t], rec["tau"][:, t] = s.q[:n], s.dq[:n], s.tau[:n]
        feet[:, t, 0], feet[:, t, 1] = s.left_foot_pos[:n, :2], s.right_foot_pos[:n, :2]
        base_xy[:, t] = s.base_pos[:n, :2]
        if gates[0] is not None:
            if gates[1] is None:
                gates[1] = np.zeros((n, steps, gates[0].shape[1]), np.float32)
            gates[1][:, t] = gates[0][:n]
        if pushes is not None:
            stood, fallen = crit.standing(s.base_height[:n], s.uprightness[:n]), crit.fallen(s.base_height[:n])
            _update_pushes(pushes, t, steps, stood, fallen, alive, cfg, dt, env, rng)
        if progress is not None:
            progress()

    trial = run_trials(env, act, n, steps, record, times)
    traj = Trajectory(**vars(trial), q=rec["q"], dq=rec["dq"], tau=rec["tau"], feet_xy=feet, gate_weights=gates[1],
                      base_xy=base_xy)
    window_end = pushes.first_push if pushes is not None else np.full(n, steps)
    return traj, window_end, pushes, conditions


def _gate_usage(traj: Trajectory, trial_posture: np.ndarray, num_postures: int, robot) -> tuple[np.ndarray, ...]:
    """Sum of gate weights and step counts per (posture, stage) over valid steps (Fig. 3)."""
    from fallrec.training.sim.rewards import getup_stage_of

    stage = getup_stage_of(traj.base_height, robot)                 # (n, T) in 1..3
    key = (trial_posture[:, None] * 3 + stage - 1)[traj.valid]      # (valid steps,)
    w = traj.gate_weights[traj.valid]                               # (valid steps, E)
    cells = num_postures * 3
    sums = np.stack([np.bincount(key, weights=w[:, e], minlength=cells) for e in range(w.shape[1])], axis=1)
    steps = np.bincount(key, minlength=cells)
    return sums.reshape(num_postures, 3, -1), steps.reshape(num_postures, 3)


def _jsonable(value) -> bool:
    try:
        json.dumps(value)
        return True
    except (TypeError, ValueError):
        return False


@dataclass
class TrialBatch:
    """One batch of fallrec-eval's trials, as `trial_batches` yields it."""
    index: int                   # b: the batch's trials are drawn from default_rng([seed, b])
    trial_posture: np.ndarray    # (n,) posture index of each trial
    traj: Trajectory
    window_end: np.ndarray       # (n,) last control step of each trial's window
    pushes: PushState | None
    conditions: dict[str, np.ndarray]
    env: object                  # the FallRecoveryEnv that ran it (criteria, robot, step_dt)


def trial_batches(controller: Controller, cfg: EvalCfg, progress_factory=None, times: StepTimes | None = None):
    """fallrec-eval's trials, batch by batch. One env runs every batch, and each batch draws its trials from its
    own seeded streams, so every checkpoint, and every tool that reads the trajectories, gets the same trials. The
    env (and a planner controller's workers) close when the generator ends or is closed."""
    from fallrec.training.sim.env import FallRecoveryEnv

    sizes = batch_sizes(cfg.trials, cfg.batch_size)
    postures_all = trial_postures(cfg.trials, len(cfg.postures))
    env = FallRecoveryEnv(env_cfg_for(cfg, controller.metadata), num_envs=sizes[0], seed=cfg.seed)
    try:
        controller.bind(env, cfg.seed, cfg.planner)
        steps = round(cfg.episode_seconds / env.step_dt)
        advance = progress_factory(controller.name, len(sizes) * steps) if progress_factory else None
        offset = 0
        for b, n in enumerate(sizes):
            env.rng = np.random.default_rng([cfg.seed, b])  # same trials for every checkpoint
            rng = np.random.default_rng([cfg.seed, b, 1])
            tp = postures_all[offset:offset + n]
            traj, window_end, pushes, conditions = run_batch(env, controller, cfg, cfg.postures, tp, rng,
                                                             advance, times)
            yield TrialBatch(b, tp, traj, window_end, pushes, conditions, env)
            offset += n
    finally:
        if controller.planner is not None:
            controller.planner.close()
        env.close()


def run_checkpoint(controller: Controller, cfg: EvalCfg, progress_factory=None) -> CheckpointResult:
    postures_all = trial_postures(cfg.trials, len(cfg.postures))
    start, cpu_start = time.perf_counter(), time.process_time()
    times = StepTimes()
    per_trial: dict[str, list[np.ndarray]] = {}
    conditions: dict[str, list[np.ndarray]] = {}
    gate_sum, gate_steps = None, np.zeros((len(cfg.postures), 3), np.int64)
    push_parts: list[PushState] = []
    unstable, step_dt = 0, None
    for batch in trial_batches(controller, cfg, progress_factory, times):
        traj, env = batch.traj, batch.env
        step_dt = env.step_dt
        for k, v in batch.conditions.items():
            conditions.setdefault(k, []).append(v)
        measured = trial_metrics(traj, env.criteria, env.robot.torque_limit, env.robot.joint_range,
                                 batch.window_end)
        measured.update(trial_outcomes(traj, env.criteria, batch.window_end))
        for k, v in measured.items():
            per_trial.setdefault(k, []).append(v)
        if traj.gate_weights is not None:
            sums, counts = _gate_usage(traj, batch.trial_posture, len(cfg.postures), env.robot)
            gate_sum = sums if gate_sum is None else gate_sum + sums
            gate_steps += counts
        if batch.pushes is not None:
            push_parts.append(batch.pushes)
        unstable += int((~traj.valid[:, -1]).sum())  # trials the env ended (exploding physics)
    compute = compute_summary(times, step_dt, controller)
    push_stats = None
    if cfg.push_mps:
        cat = {k: np.concatenate([getattr(p, k) for p in push_parts]) for k in ("applied", "recovered",
                                                                                 "knocked_down")}
        push_stats = PushStats(cfg.push_mps, cfg.push_window_s, cat["applied"], cat["recovered"],
                               cat["knocked_down"])
    meta = {k: v for k, v in controller.metadata.items() if _jsonable(v)}
    group, description = table_group(controller)
    return CheckpointResult(
        name=controller.name, source=controller.source, kind=controller.kind, metadata=meta,
        postures=cfg.postures, trial_posture=postures_all,
        per_trial={k: np.concatenate(v) for k, v in per_trial.items()},
        conditions={k: np.concatenate(v) for k, v in conditions.items()},
        gate_sum=gate_sum, gate_steps=gate_steps, pushes=push_stats, elapsed_s=time.perf_counter() - start,
        cpu_s=time.process_time() - cpu_start,
        unstable_resets=unstable, group=group, description=description, compute=compute)
