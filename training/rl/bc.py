"""A behaviour-cloning warm start on the privileged planner's get-ups (issue 22, item 3: cheaper early learning).

    record: the planner (PredictiveSampler, planner/sampling.py) drives fallen robots of a preset's *training* env
            (its randomization, terrain and latency, at full range; no assist force, no pushes, nothing ends an
            episode) from the four fallen postures in turn. Per control step, the observation groups the actor and
            its height estimator read (`obs["policy"]`, `obs["height"]`) as the env returned them, and the action
            the planner chose (the env's action space, as eval's planner Controller acts) are kept, until the robot
            has stood `hold_s` without a break. A robot that does not get there within `seconds`, or fails the one
            success rule (sim/trials.py: stood, never fallen afterwards, never reset), is left out.
    fit:    the preset's actor, built as the Trainer builds it (MoEPPO.build), its observation normalizer set from
            the training get-ups, learns the planner's action as its mean (MSE), the height estimator the true base
            height (eq. 3), plus the gate's auxiliary terms (eq. 7-9) as PPO adds them. 10 % of the get-ups (not of
            the steps) are held out for the validation loss.
    out:    a training checkpoint at iteration 0 (policy_io.TRAIN_FORMAT): the clone, a fresh critic and fresh
            optimizers, the action std at the preset's init_std, no env state, and a `warm_start` field saying where
            it came from. `fallrec-train --init-from bc.pt --out runs/Y` trains the preset from it, and
            `fallrec-train --recipe bc --init-from bc.pt --out runs/Y` runs a recipe's phases from it.

    dagger: rl/dagger.py's rounds from a warm start: the clone drives (the planner, per robot with probability beta),
            the planner's label() labels every K-th state; the rows (one get-up per robot, label as action) join the
            dataset, and the clone is fitted again from scratch on the union (fit_clone). The last clone is written
            like fit's (warm_start method "dagger"); --save-data writes the union in the dataset format.

    python -m fallrec.training.rl.bc record --preset cpu --robots 256 --seconds 8 --seed 0 --out runs/bc/getups.npz
    python -m fallrec.training.rl.bc fit --data runs/bc/getups.npz --preset cpu --out runs/bc/bc.pt --epochs 30
    python -m fallrec.training.rl.bc dagger --data runs/bc/getups.npz --init runs/bc/bc.pt --preset cpu --rounds 3 \
        --robots 64 --seconds 6 --label-every 5 --beta 0.5 --out runs/bc/dagger.pt

The planner reads the true simulator state; the clone only ever sees the proprioceptive history, so what is
learned stays a deployable policy (the same split as the reverse curriculum's recorded get-ups, planner/getups.py).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import hashlib
import json
import math
import sys
import time
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict

from fallrec.training.planner import PlannerCfg, PredictiveSampler
from fallrec.training.rl import aux_losses, dagger
from fallrec.training.rl.export import default_env_factory
from fallrec.training.rl.policy_io import (
    FORMAT_VERSION,
    TRAIN_FORMAT,
    CheckpointError,
    atomic_save,
    load_state_checked,
    read_checkpoint,
)
from fallrec.training.rl.ppo import HEIGHT_KEY, OBS_GROUPS, MoEPPO
from fallrec.training.rl.presets import Preset, as_json, config_diff, get_preset, preset_identity, saved_preset
from fallrec.training.sim.config import EnvCfg, env_cfg_from_overrides
from fallrec.training.sim.env import FallRecoveryEnv
from fallrec.training.sim.resets import FALLEN_POSTURES
from fallrec.training.sim.trials import HeldStand, StepTimes, reset_to_postures, run_trials, stand_then_fall
from fallrec.training.sim.trials import first_stand_s as first_stand_time

DATASET_FORMAT = "fallrec-bc-dataset"
DATASET_VERSION = 1
# The observation groups recorded: what the actor reads and the height estimator's label.
GROUPS = (*OBS_GROUPS["actor"], HEIGHT_KEY)
# On top of the preset's training env: no aids and no probe slice (every robot runs the same task), nothing that
# ends an episode (a reset would cut a get-up; the success rule judges falls), no pushes (a get-up ends 1 s after
# standing, so a push would only break holds). Randomization, terrain and latency stay the training's; the
# env's schedule is not driven by a trainer, so they are at their full ranges.
RECORD_ENV: dict[str, Any] = {
    "probe_fraction": 0.0,
    "curriculum.assist_force": False,
    "randomization.push_mps": None,
    "termination.fall_after_stand": False,
    "episode_s": 1e7,
}


class BCError(ValueError):
    """A bad input of record or fit: an argument, a dataset file, or a dataset that does not fit the preset."""


def recording_env_cfg(preset: Preset, nthread: int = 2) -> EnvCfg:
    """The env a preset's get-ups are recorded in: its training env (env_overrides) plus RECORD_ENV."""
    cfg = env_cfg_from_overrides({**preset.env_overrides, **RECORD_ENV, "nthread": nthread})
    if cfg.host.enabled:
        raise BCError(f"preset {preset.name}: HoST's env rescales actions by its curriculum's beta, which the "
                      "planner's actions do not follow; record with a FallRecoveryEnv preset")
    return cfg


def clone_refusal(preset: Preset) -> str | None:
    """Why the planner's get-ups cannot be recorded for `preset` (the recording env refuses it), or None."""
    try:
        recording_env_cfg(preset)
    except BCError as err:
        return str(err)
    return None


def recording_key(preset: Preset, robots: int, seconds: float, seed: int, hold_s: float) -> str:
    """What a recording depends on, as a short hash: two presets with one key record the same get-ups (their
    recording envs agree), so a campaign of several presets records once per key (table3.py). The env enters
    as the fields it sets away from EnvCfg's defaults, so that a field added to EnvCfg later (at a default that
    keeps the old behaviour) leaves every key as it was; a changed default is caught by `check_dataset`, which
    compares whole envs."""
    env = _away_from(as_json(env_identity(recording_env_cfg(preset))), as_json(env_identity(EnvCfg())))
    identity = {"env": env, "robots": robots, "seconds": seconds, "seed": seed, "hold_s": hold_s}
    return hashlib.sha256(json.dumps(identity, sort_keys=True).encode()).hexdigest()[:16]


def _away_from(values: dict[str, Any], defaults: dict[str, Any]) -> dict[str, Any]:
    """The leaves of nested dict `values` that differ from (or are absent in) `defaults`."""
    out = {}
    for key, value in values.items():
        default = defaults.get(key, object())
        if isinstance(value, dict) and isinstance(default, dict):
            if inner := _away_from(value, default):
                out[key] = inner
        elif value != default:
            out[key] = value
    return out


def _with_defaults(stored: Any, defaults: Any) -> Any:
    """Nested dict `stored` with every leaf it lacks taken from `defaults`."""
    if not (isinstance(stored, dict) and isinstance(defaults, dict)):
        return stored
    return {**defaults, **{key: _with_defaults(value, defaults.get(key)) for key, value in stored.items()}}


# EnvCfg fields a recording does not depend on: the thread count, and the reward settings (the planner acts on its
# own cost, planner/cost.py; rewards change neither the physics, the observations nor, in the recording env, when
# a robot's steps end). So the no-phi and no-adaptive rows of Table III clone the get-ups ours records.
NOT_RECORDED = ("nthread", "rewards")


def env_identity(cfg: EnvCfg | dict[str, Any]) -> dict[str, Any]:
    """What a dataset's data depends on in its env config (or in a dataset's stored `env`, which older datasets
    wrote with every field). A stored env lacks the fields EnvCfg gained after it was recorded: they read as
    their defaults, which keep the behaviour the recording had."""
    fields = _with_defaults(cfg, as_json(dataclasses.asdict(EnvCfg()))) if isinstance(cfg, dict) \
        else dataclasses.asdict(cfg)
    return {k: v for k, v in fields.items() if k not in NOT_RECORDED}


def obs_layout(env, obs: TensorDict) -> dict[str, Any]:
    """The observation groups' shapes and the action mapping of an env: what the actor reads and writes."""
    a = env.cfg.action
    return {"groups": {g: list(obs[g].shape[1:]) for g in GROUPS}, "num_actions": int(env.num_actions),
            "robot": env.robot.name, "joint_names": list(env.robot.joint_names), "step_dt": float(env.step_dt),
            "action": {"mode": a.mode, "scale": float(a.scale), "clip": float(a.clip)}}


# ------------------------------------------------------------------------------------------------- dataset


@dataclass
class GetupDataset:
    """Planner get-ups, step by step. The steps of get-up g are contiguous rows in time order (`getup` == g). A
    DAgger get-up (from index meta["dagger"][i]["rounds"][r]["getups"][0] on) holds every K-th step of one robot's
    rollout, its action the planner's label there."""

    obs: dict[str, np.ndarray]   # group -> (S, *shape) float32, as the env returned it before the step
    actions: np.ndarray          # (S, A) float32: the planner's action applied at that step
    getup: np.ndarray            # (S,) int32: index of the row's get-up
    posture: np.ndarray          # (G,) str: fallen posture each get-up started from
    first_stand_s: np.ndarray    # (G,) float: time of its first standing step
    meta: dict[str, Any]         # preset, seed, robots, seconds, env identity, obs layout, planner, summary

    @property
    def num_getups(self) -> int:
        return len(self.posture)

    @property
    def num_steps(self) -> int:
        return len(self.actions)

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        arrays = {f"obs_{g}": v for g, v in self.obs.items()}
        tmp = path.with_name(f".{path.name}.tmp.npz")
        np.savez_compressed(tmp, actions=self.actions, getup=self.getup, posture=self.posture.astype(str),
                            first_stand_s=self.first_stand_s, meta=np.array(json.dumps(self.meta)), **arrays)
        tmp.replace(path)
        return path

    @classmethod
    def load(cls, path: str | Path) -> GetupDataset:
        path = Path(path)
        if not path.is_file():
            raise BCError(f"{path}: no such dataset file")
        try:
            with np.load(path, allow_pickle=False) as z:
                files = {k: z[k] for k in z.files}
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as err:
            raise BCError(f"{path}: not a dataset .npz ({type(err).__name__}: {err})") from err
        try:
            meta = json.loads(str(files.pop("meta")))
        except (KeyError, json.JSONDecodeError):
            raise BCError(f"{path}: not a {DATASET_FORMAT} file (no metadata)") from None
        if meta.get("format") != DATASET_FORMAT:
            raise BCError(f"{path}: not a {DATASET_FORMAT} file (format {meta.get('format')!r})")
        if meta.get("version") != DATASET_VERSION:
            raise BCError(f"{path}: dataset version {meta.get('version')}, this code reads {DATASET_VERSION}")
        missing = sorted({"actions", "getup", "posture", "first_stand_s", *(f"obs_{g}" for g in GROUPS)}
                         - set(files))
        if missing:
            raise BCError(f"{path}: dataset lacks {missing}")
        data = cls({g: files[f"obs_{g}"] for g in GROUPS}, files["actions"], files["getup"], files["posture"],
                   files["first_stand_s"], meta)
        data.check(str(path))
        return data

    def check(self, source: str) -> None:
        """Shapes agree with each other and the rows are grouped by get-up, 0 to G-1 in order."""
        s, g = self.num_steps, self.num_getups
        lengths = {**{f"obs_{k}": len(v) for k, v in self.obs.items()}, "getup": len(self.getup)}
        bad = [f"{name} has {n} rows" for name, n in lengths.items() if n != s]
        if len(self.first_stand_s) != g:
            bad.append(f"first_stand_s has {len(self.first_stand_s)} entries")
        if not np.array_equal(np.unique(self.getup), np.arange(g)) or np.any(np.diff(self.getup) < 0):
            bad.append("rows are not grouped by get-up 0..G-1")
        if bad:
            raise BCError(f"{source}: inconsistent dataset ({s} steps, {g} get-ups): {'; '.join(bad)}")
        if not g:
            raise BCError(f"{source}: the dataset holds no get-up")

    def split(self, validation: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
        """Row indices of the training and the held-out get-ups: round(validation * G) whole get-ups, at least
        one when there are two or more and validation > 0."""
        g = self.num_getups
        n_val = 0 if validation <= 0 or g < 2 else min(g - 1, max(1, round(validation * g)))
        held = np.random.default_rng(seed).permutation(g)[:n_val]
        is_val = np.isin(self.getup, held)
        return np.flatnonzero(~is_val), np.flatnonzero(is_val)


def record_dataset(preset: Preset, robots: int, seconds: float, seed: int = 0, hold_s: float = 1.0,
                   nthread: int = 2, planner_cfg: PlannerCfg | None = None,
                   postures: tuple[str, ...] = FALLEN_POSTURES,
                   log: Callable[[str], None] | None = None) -> GetupDataset:
    """Planner get-ups of `robots` robots (postures in turn) in the preset's recording env; see the module doc."""
    if robots < 1 or not seconds > 0 or hold_s < 0 or not postures:
        raise BCError(f"need robots >= 1, seconds > 0, hold >= 0 and a posture; got {robots}, {seconds}, {hold_s}, "
                      f"{postures}")
    cfg = recording_env_cfg(preset, nthread)
    planner_cfg = planner_cfg or PlannerCfg(seed=seed)
    log = log or functools.partial(print, flush=True)
    env = FallRecoveryEnv(cfg, num_envs=robots, seed=seed)
    ids = np.arange(robots)
    names = np.array(postures)[ids % len(postures)]
    reset_to_postures(env, list(names))
    try:
        planner = PredictiveSampler(env, planner_cfg)
    except ValueError as err:
        env.close()
        raise BCError(f"planner: {err}") from None
    steps = max(1, int(round(seconds / env.step_dt)))
    held = HeldStand(robots, max(1, int(round(hold_s / env.step_dt))))
    rows: list[tuple[np.ndarray, int, dict[str, np.ndarray], np.ndarray]] = []
    obs = env.get_observations()
    layout = obs_layout(env, obs)
    times = StepTimes()

    def act(obs):
        active = held.active
        chosen = planner.act(active).astype(np.float32)
        actions = np.zeros((robots, env.num_actions), np.float32)  # robots done hold the default pose
        actions[active] = chosen
        rows.append((active, len(rows), {g: obs[g].numpy()[active].copy() for g in GROUPS}, chosen))
        return torch.from_numpy(actions)

    def on_step(t, s, alive) -> bool:
        finished = held.update(t, env.standing(s), alive)
        if (t + 1) % 50 == 0:
            log(f"  {(t + 1) * env.step_dt:4.1f} s: {int((held.done > 0).sum())}/{robots} held {hold_s:g} s")
        return finished

    t0 = time.perf_counter()
    try:
        record = run_trials(env, act, robots, steps, on_step, times)
    finally:
        planner.close()
        env.close()
    wall = time.perf_counter() - t0
    # The success rule over each robot's own window: stood, never fallen afterwards, never reset.
    done, end = held.done, held.window_end(steps)
    t_stand, fell, ran_to_end = stand_then_fall(record, env.criteria, end)
    stood = ran_to_end & (t_stand >= 0)
    kept = np.flatnonzero(stood & ~fell & (done > 0))
    recorded = sum(len(r[0]) for r in rows)
    summary = {  # every robot in one of: kept, unstable, never stood, fell after standing, not held in time
        "kept": int(len(kept)), "unstable": int((~ran_to_end).sum()), "never_stood": int((ran_to_end & ~stood).sum()),
        "fell_after_standing": int((stood & fell).sum()), "not_held_in_time": int((stood & ~fell & (done < 0)).sum()),
        "per_posture": {p: f"{int(np.isin(kept, ids[names == p]).sum())}/{int((names == p).sum())}"
                        for p in dict.fromkeys(postures)},
        "median_first_stand_s": float(np.median(t_stand[kept] + 1) * env.step_dt) if len(kept) else None,
        "median_end_s": float(np.median(done[kept]) * env.step_dt) if len(kept) else None,
        "wall_s": wall, "robot_steps": int(recorded), "planner_ms_per_robot_step": 1e3 * times.act_s / max(recorded, 1),
    }
    if not len(kept):
        raise BCError(f"no robot of {robots} passed the success rule with a {hold_s:g} s hold within {seconds:g} s "
                      f"({summary}): nothing to record")
    robot = np.concatenate([r[0] for r in rows])
    step = np.concatenate([np.full(len(r[0]), r[1]) for r in rows])
    getup_of_robot = np.full(robots, -1)
    getup_of_robot[kept] = np.arange(len(kept))
    keep = np.flatnonzero(getup_of_robot[robot] >= 0)
    keep = keep[np.lexsort((step[keep], getup_of_robot[robot[keep]]))]
    meta = {"format": DATASET_FORMAT, "version": DATASET_VERSION, "preset": preset.name, "seed": seed,
            "robots": robots, "seconds": seconds, "hold_s": hold_s, "postures": list(postures),
            "robot_ids": kept.tolist(), "env": env_identity(cfg), "layout": layout,
            "planner": dataclasses.asdict(planner_cfg), "summary": summary}
    data = GetupDataset({g: np.concatenate([r[2][g] for r in rows])[keep] for g in GROUPS},
                        np.concatenate([r[3] for r in rows])[keep], getup_of_robot[robot[keep]].astype(np.int32),
                        names[kept], ((t_stand[kept] + 1) * env.step_dt).astype(np.float64), meta)
    data.check("recording")
    if not np.array_equal(np.bincount(data.getup, minlength=len(kept)), done[kept]):
        raise AssertionError("a kept get-up lacks some of its steps")  # the loop records every active step
    return data


# --------------------------------------------------------------------------------------------------- fit


def check_dataset(data: GetupDataset, preset: Preset, layout: dict[str, Any], source: str) -> None:
    """The dataset must come from this preset's recording env and fit its actor's observation and action layout."""
    diff = config_diff(data.meta.get("layout", {}), layout, ("dataset", "preset"))
    if diff:
        raise BCError(f"{source}: its observation/action layout does not fit preset {preset.name}'s env: "
                      + "; ".join(diff[:6]))
    diff = config_diff(env_identity(data.meta.get("env", {})), env_identity(recording_env_cfg(preset)),
                       ("dataset", "preset"))
    if diff:
        raise BCError(f"{source}: recorded with preset {data.meta.get('preset')!r}, whose env differs from "
                      f"{preset.name!r}'s: " + "; ".join(diff[:6]) + f"; record it again with --preset {preset.name}")


@dataclass
class FitCfg:
    epochs: int = 30
    batch_size: int = 1024
    learning_rate: float = 1e-3
    validation: float = 0.1      # share of the get-ups held out
    seed: int = 0

    def validate(self) -> None:
        if self.epochs < 1 or self.batch_size < 1 or not self.learning_rate > 0 or not 0 <= self.validation < 1:
            raise BCError(f"need epochs >= 1, batch_size >= 1, learning_rate > 0, 0 <= validation < 1; got {self}")


def _losses(alg: MoEPPO, x: torch.Tensor, y: torch.Tensor, h: torch.Tensor | None) -> dict[str, torch.Tensor]:
    """Action MSE of the actor's mean, the estimator's MSE and the gate terms (eq. 7-9) on raw observations x."""
    head = alg.actor.mlp.forward_all(alg.actor.obs_normalizer(x))
    terms = {"action_mse": (head.actions - y).square().mean()}
    loss = terms["action_mse"]
    if head.height is not None and h is not None:
        terms["height_mse"] = (head.height - h).square().mean()
        loss = loss + terms["height_mse"]
    if head.gate_weights is not None and alg.cfg.use_aux_loss:
        loss = loss + alg.cfg.lambda_balance * aux_losses.balance_loss(head.gate_weights) \
            + alg.cfg.lambda_div * aux_losses.diversity_loss(head.gate_weights)
    terms["loss"] = loss
    return terms


def _tensors(alg: MoEPPO, obs: dict[str, np.ndarray], actions: np.ndarray
             ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """Rows as the loss reads them: the actor's observations, the target actions, the height (if estimated)."""
    x = torch.from_numpy(np.ascontiguousarray(obs[OBS_GROUPS["actor"][0]], np.float32))
    y = torch.from_numpy(np.ascontiguousarray(actions, np.float32))
    h = None if alg.actor.mlp.estimator is None else torch.from_numpy(obs[HEIGHT_KEY].reshape(-1).astype(np.float32))
    return x, y, h


@torch.no_grad()
def evaluate(alg: MoEPPO, x: torch.Tensor, y: torch.Tensor, h: torch.Tensor | None,
             batch: int = 8192) -> dict[str, float]:
    """Row-weighted means of the loss terms over a set of rows (nothing for an empty set)."""
    if not len(x):
        return {}
    sums: dict[str, float] = {}
    for i in range(0, len(x), batch):
        part = _losses(alg, x[i:i + batch], y[i:i + batch], None if h is None else h[i:i + batch])
        for k, v in part.items():
            sums[k] = sums.get(k, 0.0) + float(v) * len(x[i:i + batch])
    return {k: v / len(x) for k, v in sums.items()}


def preset_alg(preset: Preset, seed: int, data: GetupDataset, source: str,
               env_factory: Callable = default_env_factory) -> MoEPPO:
    """The preset's MoEPPO built as the Trainer builds it (on a one-robot env of the preset, torch seeded with
    `seed`), after checking that `data` fits that env (check_dataset)."""
    torch.manual_seed(seed)
    env = env_factory(env_cfg_from_overrides(preset.env_overrides), 1, seed)  # the env the Trainer builds
    try:
        obs = env.get_observations()
        check_dataset(data, preset, obs_layout(env, obs), source)
        return MoEPPO.build(obs, 1, env.num_actions, preset.policy, preset.algo, preset.critic_hidden, "cpu")
    finally:
        if hasattr(env, "close"):
            env.close()


def fit_clone(data: GetupDataset, preset: Preset, cfg: FitCfg | None = None, source: str = "dataset",
              env_factory: Callable = default_env_factory,
              log: Callable[[str], None] | None = None) -> tuple[MoEPPO, list[dict[str, Any]]]:
    """The preset's MoEPPO (actor, a fresh critic, fresh optimizers) with the actor cloned on `data`; and the
    per-epoch losses (epoch 0: before fitting)."""
    cfg = cfg or FitCfg()
    cfg.validate()
    log = log or functools.partial(print, flush=True)
    alg = preset_alg(preset, cfg.seed, data, source, env_factory)
    actor = alg.actor
    x, y, h = _tensors(alg, data.obs, data.actions)
    train, val = (torch.from_numpy(i) for i in data.split(cfg.validation, cfg.seed))
    # The normalizer from the training get-ups, once (as a fresh run's first update sets it from its rollout); PPO
    # keeps updating it from there.
    actor.update_normalization(TensorDict({OBS_GROUPS["actor"][0]: x[train]}, batch_size=[len(train)]))
    params = list(actor.mlp.parameters())  # estimator, encoder, gate, experts; not the action std
    optimizer = torch.optim.Adam(params, lr=cfg.learning_rate)
    generator = torch.Generator().manual_seed(cfg.seed)
    history: list[dict[str, Any]] = []

    def record(epoch: int, seconds: float) -> None:
        sets = {"train": train, "validation": val}
        entry: dict[str, Any] = {"epoch": epoch, "seconds": seconds}
        for name, rows in sets.items():
            entry[name] = evaluate(alg, x[rows], y[rows], None if h is None else h[rows])
        history.append(entry)
        parts = []
        for name in sets:
            terms = entry[name]
            if terms:
                height = (f", height rmse {100 * math.sqrt(terms['height_mse']):.2f} cm"
                          if "height_mse" in terms else "")
                parts.append(f"{name} action mse {terms['action_mse']:.4f}{height}")
        log(f"epoch {epoch:3d}/{cfg.epochs}: " + " | ".join(parts) + f" ({seconds:.1f} s)")

    held = len(np.unique(data.getup[val.numpy()]))
    log(f"cloning {preset.name}'s actor on {data.num_getups - held} get-ups ({len(train)} steps); {held} held out "
        f"({len(val)} steps)")
    record(0, 0.0)
    for epoch in range(1, cfg.epochs + 1):
        start = time.perf_counter()
        order = train[torch.randperm(len(train), generator=generator)]
        for i in range(0, len(order), cfg.batch_size):
            rows = order[i:i + cfg.batch_size]
            loss = _losses(alg, x[rows], y[rows], None if h is None else h[rows])["loss"]
            optimizer.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, preset.algo.max_grad_norm)
            optimizer.step()
        record(epoch, time.perf_counter() - start)
    with torch.no_grad():  # the preset's initial exploration noise (PolicyCfg.init_std), as a fresh run's
        actor.distribution.std_param.fill_(preset.policy.init_std)
    return alg, history


def clone_checkpoint(alg: MoEPPO, preset: Preset, seed: int, warm_start: dict[str, Any]) -> dict[str, Any]:
    """A training checkpoint (trainer.Trainer._checkpoint's fields) of a run that has not trained yet: iteration
    0, the clone's actor, the rest fresh; `warm_start` says where the actor came from (the Trainer keeps it in its
    checkpoints and config.json)."""
    return {
        "format": TRAIN_FORMAT,
        "version": FORMAT_VERSION,
        "iteration": 0,
        "total_samples": 0,
        "run": {"preset": preset_identity(preset), "num_envs": preset.num_envs, "seed": seed, "world_size": 1,
                "device": "cpu"},
        "alg": alg.save(),
        "learning_rate": alg.learning_rate,
        "torch_rng": torch.get_rng_state(),  # the Trainer reseeds a warm start with its own seed
        "env_state": {},  # fresh curricula, assist force and random stream
        "episode_stats": {},
        "warm_start": warm_start,
    }


def fit_to_checkpoint(data_path: str | Path, preset: Preset, out: str | Path, cfg: FitCfg | None = None,
                      env_factory: Callable = default_env_factory,
                      log: Callable[[str], None] | None = None) -> tuple[Path, list[dict[str, Any]]]:
    """Load a dataset, clone the preset's actor on it and write the warm-start checkpoint to `out`."""
    cfg = cfg or FitCfg()
    cfg.validate()
    out = Path(out)
    if out.exists():
        raise BCError(f"{out} already exists; choose another --out")
    data = GetupDataset.load(data_path)
    alg, history = fit_clone(data, preset, cfg, str(data_path), env_factory, log)
    train, val = data.split(cfg.validation, cfg.seed)
    warm_start = {
        "method": "behaviour_cloning",
        "dataset": str(data_path),
        "dataset_sha256": hashlib.sha256(Path(data_path).read_bytes()).hexdigest(),
        "dataset_preset": data.meta.get("preset"),
        "dataset_seed": data.meta.get("seed"),
        "getups": data.num_getups,
        "validation_getups": int(len(np.unique(data.getup[val]))),
        "train_steps": int(len(train)),
        "fit": dataclasses.asdict(cfg),
        "final": history[-1],
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_save(clone_checkpoint(alg, preset, cfg.seed, warm_start), out)
    return out, history


# ------------------------------------------------------------------------------------------------ DAgger


def dagger_to_checkpoint(data_path: str | Path, init_path: str | Path, preset: Preset, out: str | Path,
                         cfg: dagger.DaggerCfg | None = None, fit: FitCfg | None = None,
                         planner_cfg: PlannerCfg | None = None, nthread: int = 2,
                         postures: tuple[str, ...] = FALLEN_POSTURES, save_data: str | Path | None = None,
                         env_factory: Callable = default_env_factory,
                         log: Callable[[str], None] | None = None) -> tuple[Path, list[dict[str, Any]]]:
    """DAgger (rl/dagger.py) from a warm start. After each round its rows (the planner's labels as actions, one
    get-up per robot) join the dataset and the clone is fitted again from scratch (fit_clone) on the union; the
    last clone is written as a warm-start checkpoint. Returns its path and the per-round summaries."""
    cfg = cfg or dagger.DaggerCfg()
    fit = fit or FitCfg(seed=cfg.seed)
    for c in (cfg, fit):
        try:
            c.validate()
        except ValueError as err:
            raise BCError(str(err)) from None
    log = log or functools.partial(print, flush=True)
    out = Path(out)
    if out.exists():
        raise BCError(f"{out} already exists; choose another --out")
    if save_data is not None and Path(save_data).suffix != ".npz":
        raise BCError(f"--save-data {save_data}: the dataset is an .npz file")
    data = GetupDataset.load(data_path)
    try:
        init = dagger.read_init(init_path, preset)
        alg = preset_alg(preset, fit.seed, data, str(data_path), env_factory)
        load_state_checked(alg.actor, init["alg"]["actor_state_dict"], f"{init_path} (actor)")
    except CheckpointError as err:
        raise BCError(f"--init: {err}") from None
    sha = hashlib.sha256(Path(data_path).read_bytes()).hexdigest()
    if sha not in (init["warm_start"].get("dataset_sha256"), init["warm_start"].get("aggregated_sha256")):
        log(f"note: {init_path} was not fitted on {data_path}; each refit starts from scratch on it and the new rows")
    planner_cfg = planner_cfg or PlannerCfg(seed=cfg.seed)
    run_meta = {"init": str(init_path), "init_sha256": hashlib.sha256(Path(init_path).read_bytes()).hexdigest(),
                "dagger": dataclasses.asdict(cfg), "rounds": []}
    meta = {**data.meta, "dagger": [*data.meta.get("dagger", []), run_meta]}  # the dataset's DAgger runs
    state: dict[str, Any] = {"union": data, "alg": alg, "history": []}
    env = FallRecoveryEnv(recording_env_cfg(preset, nthread), num_envs=cfg.robots, seed=cfg.seed)

    def refit(ro: dagger.Rollouts) -> tuple[dagger.Policy, dict[str, Any]]:
        union, old = state["union"], state["alg"]
        robots, rows, rank = ro.kept()
        new = {g: ro.obs[g][rows] for g in GROUPS}
        first = union.num_getups
        union = GetupDataset({g: np.concatenate([union.obs[g], new[g]]) for g in GROUPS},
                             np.concatenate([union.actions, ro.labels[rows]]),
                             np.concatenate([union.getup, first + rank]).astype(np.int32),
                             np.concatenate([union.posture, ro.posture[robots]]),
                             np.concatenate([union.first_stand_s, first_stand_time(ro.first_stand[robots],
                                                                                   env.step_dt)]), meta)
        union.check("DAgger aggregation")
        x, y, h = _tensors(old, new, ro.labels[rows])
        before = evaluate(old, x, y, h)  # the clone that drove this round
        new_alg, history = fit_clone(union, preset, fit, f"{data_path} + DAgger", env_factory, lambda _: None)
        after = evaluate(new_alg, x, y, h)
        state.update(union=union, alg=new_alg, history=history)
        return dagger.mean_action(new_alg.actor), {
            "rows_added": int(len(rows)), "getups": [first, union.num_getups], "robot_ids": robots.tolist(),
            "total_rows": union.num_steps, "new_rows_before": before, "new_rows_after": after,
            "fit_start": history[0], "fit_final": history[-1]}

    try:
        planner = PredictiveSampler(env, planner_cfg)
    except ValueError as err:
        env.close()
        raise BCError(f"planner: {err}") from None
    try:
        run_meta["rounds"] = dagger.run(env, planner, cfg, postures, dagger.mean_action(alg.actor), refit, GROUPS, log)
    finally:
        planner.close()
        env.close()
    union, history = state["union"], state["history"]
    train, val = union.split(fit.validation, fit.seed)
    warm_start = {
        "method": "dagger", "dataset": str(data_path),
        "dataset_sha256": sha, "dataset_preset": data.meta.get("preset"), "dataset_seed": data.meta.get("seed"),
        "init": run_meta["init"], "init_sha256": run_meta["init_sha256"],
        "init_method": init["warm_start"].get("method"), "rounds": cfg.rounds,
        "labels": sum(r["labels"] for r in run_meta["rounds"]), "beta": cfg.beta, "dagger": run_meta["dagger"],
        "planner": dataclasses.asdict(planner_cfg), "getups": union.num_getups,
        "dagger_getups": union.num_getups - data.num_getups,
        "validation_getups": int(len(np.unique(union.getup[val]))), "train_steps": int(len(train)),
        "fit": dataclasses.asdict(fit), "per_round": run_meta["rounds"], "final": history[-1],
    }
    if save_data is not None:
        path = union.save(save_data)
        warm_start |= {"aggregated_dataset": str(path),
                       "aggregated_sha256": hashlib.sha256(path.read_bytes()).hexdigest()}
        log(f"aggregated dataset ({union.num_steps} rows, {union.num_getups} get-ups) -> {path}")
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_save(clone_checkpoint(state["alg"], preset, cfg.seed, warm_start), out)
    return out, run_meta["rounds"]


# --------------------------------------------------------------------------------------------------- CLI


def init_preset(path: str | Path) -> Preset:
    """The preset a warm start's checkpoint records (a recipe run's phase preset has no name --preset knows)."""
    try:
        return saved_preset(read_checkpoint(path, TRAIN_FORMAT).get("run"), path)
    except CheckpointError as err:
        raise BCError(f"--init: {err}; name a preset with --preset") from None


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m fallrec.training.rl.bc", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    rec = sub.add_parser("record", help="record planner get-ups in a preset's training env into an .npz")
    rec.add_argument("--preset", default="cpu", help="whose training env (default cpu)")
    rec.add_argument("--robots", type=int, required=True, help="fallen starts, the four postures in turn")
    rec.add_argument("--seconds", type=float, required=True, help="give up on a robot not done after this")
    rec.add_argument("--hold", type=float, default=1.0, help="s of unbroken standing that end a get-up")
    rec.add_argument("--seed", type=int, default=0)
    rec.add_argument("--threads", type=int, default=2, help="MuJoCo rollout threads")
    rec.add_argument("--out", required=True, help="the .npz to write")
    fit = sub.add_parser("fit", help="clone the preset's actor on a dataset; write a warm-start training checkpoint")
    fit.add_argument("--data", required=True, help="an .npz from `record`")
    fit.add_argument("--preset", default="cpu", help="whose actor (default cpu); the dataset must be of its env")
    fit.add_argument("--out", required=True, help="the training checkpoint to write, e.g. runs/X/bc.pt")
    fit.add_argument("--seed", type=int, default=0, help="split, initialization and the checkpoint's run seed")
    dag = sub.add_parser("dagger", help="DAgger from a warm start: the clone's rollouts labelled by the planner, "
                                        "refits on the union; write a warm-start training checkpoint")
    dag.add_argument("--data", required=True, help="the .npz the labelled rows join (from record, or --save-data)")
    dag.add_argument("--init", required=True, help="the warm start whose clone drives round 1 (from fit or dagger)")
    dag.add_argument("--preset", help="whose env and actor; data and init must fit it (default: the preset --init "
                                      "was fitted on, as its checkpoint records it, e.g. a recipe run's bc:learn)")
    dag.add_argument("--out", required=True, help="the training checkpoint to write, e.g. runs/X/dagger.pt")
    dag.add_argument("--rounds", type=int, default=dagger.DaggerCfg.rounds)
    dag.add_argument("--robots", type=int, default=dagger.DaggerCfg.robots, help="per round, postures in turn")
    dag.add_argument("--seconds", type=float, default=dagger.DaggerCfg.seconds, help="a robot's rollout at most")
    dag.add_argument("--label-every", type=int, default=dagger.DaggerCfg.label_every,
                     help="control steps between labels (a label: a planner replan at that state)")
    dag.add_argument("--beta", type=float, default=dagger.DaggerCfg.beta,
                     help="probability that the planner drives a robot in round 1; round r: beta * beta_decay**(r-1)")
    dag.add_argument("--beta-decay", type=float, default=dagger.DaggerCfg.beta_decay)
    dag.add_argument("--hold", type=float, default=dagger.DaggerCfg.hold_s, help="s of standing that end a robot")
    dag.add_argument("--threads", type=int, default=2, help="MuJoCo rollout threads")
    dag.add_argument("--save-data", help="also write the aggregated dataset (.npz, the record format)")
    dag.add_argument("--seed", type=int, default=0, help="env, planner, mixing, fits and the checkpoint's run seed")
    for command in (fit, dag):
        command.add_argument("--epochs", type=int, default=FitCfg.epochs, help="per fit (dagger: per round)")
        command.add_argument("--batch-size", type=int, default=FitCfg.batch_size)
        command.add_argument("--lr", type=float, default=FitCfg.learning_rate)
        command.add_argument("--validation", type=float, default=FitCfg.validation, help="share of get-ups held out")
        command.add_argument("--torch-threads", type=int, default=1,
                             help="torch threads of the fit (default 1: a fit of these small networks beside a "
                                  "training run was 35x slower on 2 threads than on 1)")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        preset = get_preset(args.preset) if args.preset else init_preset(args.init)
        if args.command in ("fit", "dagger"):
            if args.torch_threads < 1:
                raise BCError(f"--torch-threads must be >= 1, got {args.torch_threads}")
            torch.set_num_threads(args.torch_threads)
        if args.command == "record":
            if Path(args.out).suffix != ".npz":
                raise BCError(f"--out {args.out}: the dataset is an .npz file")
            if args.threads < 1:
                raise BCError(f"--threads must be >= 1, got {args.threads}")
            data = record_dataset(preset, args.robots, args.seconds, args.seed, args.hold, args.threads)
            path = data.save(args.out)
            s = data.meta["summary"]
            print(f"{s['kept']}/{args.robots} get-ups kept ({s['per_posture']}; never stood {s['never_stood']}, "
                  f"fell after standing {s['fell_after_standing']}, not held in time {s['not_held_in_time']}, "
                  f"unstable {s['unstable']}), {data.num_steps} steps, median first stand "
                  f"{s['median_first_stand_s']:.2f} s, held by {s['median_end_s']:.2f} s; {s['wall_s']:.0f} s "
                  f"-> {path}")
        elif args.command == "dagger":
            if args.threads < 1:
                raise BCError(f"--threads must be >= 1, got {args.threads}")
            cfg = dagger.DaggerCfg(args.rounds, args.robots, args.seconds, args.label_every, args.beta, args.beta_decay,
                            args.hold, args.seed)
            fit = FitCfg(args.epochs, args.batch_size, args.lr, args.validation, args.seed)
            path, _ = dagger_to_checkpoint(args.data, args.init, preset, args.out, cfg, fit, nthread=args.threads,
                                           save_data=args.save_data)
            print(f"wrote {path}: continue with `fallrec-train --recipe bc --init-from {path} --out runs/NAME`, "
                  f"or evaluate the clone with `fallrec-eval --checkpoint {path}`")
        else:
            cfg = FitCfg(args.epochs, args.batch_size, args.lr, args.validation, args.seed)
            path, _ = fit_to_checkpoint(args.data, preset, args.out, cfg)
            print(f"wrote {path}: continue with `fallrec-train --init-from {path} --out runs/NAME` (preset "
                  f"{preset.name}) or `fallrec-train --recipe bc --init-from {path} --out runs/NAME`")
    except (BCError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
