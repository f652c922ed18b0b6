"""Initial states: the four fallen postures, `arbitrary`, `stand`, `crouch` and the pose bank.

Fallen starts come from a randomized drop-and-settle (posture orientation with noise, random heading, joint
offsets and scaling, a limp settle). Settling is the expensive part, so settled poses are precomputed once
into a pose bank cached on disk, keyed by the model and the reset settings; a reset then just samples it.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict
from pathlib import Path

import mujoco
import numpy as np
from mujoco import rollout

from .config import POSTURES, ResetCfg
from .robot import RobotDescription
from .rotations import quat_from_axis_angle, quat_mul, random_quat, random_small_rotation

FALLEN_POSTURES = POSTURES[:4]

# Base orientation of each fallen posture before noise and heading: lying on the back (chest up), on the
# front, on the left side (+y down), on the right side.
_POSTURE_ROTATION = {
    "supine": ((0.0, 1.0, 0.0), -np.pi / 2),
    "prone": ((0.0, 1.0, 0.0), np.pi / 2),
    "left": ((1.0, 0.0, 0.0), -np.pi / 2),
    "right": ((1.0, 0.0, 0.0), np.pi / 2),
}
# Deep squat that `crouch` starts interpolate towards from the default pose (feet stay parallel to the torso:
# hip + knee + ankle pitch = 0, as in the default pose).
_SQUAT = {"hip_pitch": -1.2, "knee": 2.1, "ankle_pitch": -0.9}
_BANK_VERSION = 3


def cache_dir() -> Path:
    return Path(os.environ.get("FALLREC_CACHE", Path.home() / ".cache" / "fallrec"))


def limp_model(model: mujoco.MjModel) -> mujoco.MjModel:
    """Copy of the model with the PD actuators switched off (joint damping and friction remain)."""
    limp = model.__copy__()
    limp.actuator_gainprm[:, 0] = 0.0
    limp.actuator_biasprm[:, :3] = 0.0
    return limp


def standing_qpos(robot: RobotDescription, model: mujoco.MjModel) -> np.ndarray:
    qpos = model.qpos0.copy()
    qpos[2] = robot.nominal_base_height + 0.001
    qpos[3:7] = (1.0, 0.0, 0.0, 0.0)
    qpos[7:] = robot.default_pose
    return qpos


def _drop_poses(posture: str, n: int, robot: RobotDescription, model: mujoco.MjModel, cfg: ResetCfg,
                rng: np.random.Generator) -> np.ndarray:
    """Unsettled (n, nq) start poses above the ground for one posture."""
    qpos = np.tile(model.qpos0, (n, 1))
    lo, hi = robot.joint_range[:, 0], robot.joint_range[:, 1]
    if posture == "arbitrary":
        qpos[:, 3:7] = random_quat(rng, n)
        qpos[:, 7:] = rng.uniform(lo, hi, (n, robot.num_joints))
        qpos[:, 2] = 0.45
        return qpos
    axis, angle = _POSTURE_ROTATION[posture]
    quat = np.tile(quat_from_axis_angle(np.array(axis), np.array(angle)), (n, 1))
    quat = quat_mul(random_small_rotation(rng, n, cfg.orientation_noise_rad), quat)
    if cfg.base_yaw:
        quat = quat_mul(quat_from_axis_angle(np.array([0.0, 0.0, 1.0]), rng.uniform(-np.pi, np.pi, n)), quat)
    joints = np.tile(robot.default_pose, (n, 1))
    if cfg.joint_scale is not None:
        joints = joints * rng.uniform(*cfg.joint_scale, (n, robot.num_joints))
    if cfg.joint_offset_rad is not None:
        joints = joints + rng.uniform(*cfg.joint_offset_rad, (n, robot.num_joints))
    qpos[:, 3:7] = quat
    qpos[:, 7:] = np.clip(joints, lo, hi)
    qpos[:, 2] = 0.3  # clear of the ground in any orientation; the settle drops it
    return qpos


def _crouch_poses(n: int, robot: RobotDescription, model: mujoco.MjModel, cfg: ResetCfg,
                  rng: np.random.Generator) -> np.ndarray:
    """Upright (n, nq) poses with the legs bent a random 20-70 % of the way to a deep squat (deeper ones tip
    over backwards under a PD hold), soles 2 mm above the ground; settled with the PD holding the joints."""
    squat = robot.default_pose.copy()
    for i, name in enumerate(robot.joint_names):
        for part, angle in _SQUAT.items():
            if name.endswith(part):
                squat[i] = angle
    depth = rng.uniform(0.2, 0.7, (n, 1))
    qpos = np.tile(standing_qpos(robot, model), (n, 1))
    qpos[:, 7:] = robot.default_pose + depth * (squat - robot.default_pose)
    if cfg.base_yaw:
        qpos[:, 3:7] = quat_from_axis_angle(np.array([0.0, 0.0, 1.0]), rng.uniform(-np.pi, np.pi, n))
    data = mujoco.MjData(model)
    soles = [model.site(f"{side}_foot").id for side in ("left", "right")]
    for q in qpos:  # once per bank build
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        q[2] += 0.002 - data.site_xpos[soles, 2].min()
    return qpos


def settle(model: mujoco.MjModel, qpos: np.ndarray, seconds: float, nthread: int,
           hold: np.ndarray | None = None) -> np.ndarray:
    """Let robots fall and come to rest, limp or (`hold`: (n, nu) PD targets) held; returns settled (n, nq)
    with base xy moved back to 0."""
    limp = limp_model(model) if hold is None else model
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    nstate = mujoco.mj_stateSize(limp, spec)
    data = mujoco.MjData(limp)
    state = np.zeros((len(qpos), nstate))
    for i, q in enumerate(qpos):  # once per bank build: a Python loop is fine here
        data.qpos[:], data.qvel[:] = q, 0.0
        mujoco.mj_getState(limp, data, state[i], spec)
    chunk = 20
    nsteps = max(chunk, int(round(seconds / limp.opt.timestep)))
    out = np.zeros((len(qpos), chunk, nstate))
    datas = [mujoco.MjData(limp) for _ in range(nthread)]
    with rollout.Rollout(nthread=nthread) as r:
        for _ in range(nsteps // chunk):
            control = None if hold is None else np.repeat(hold[:, None], chunk, axis=1)
            r.rollout([limp] * len(qpos), datas, state, control, nstep=chunk, state=out, skip_checks=True)
            state = out[:, -1].copy()
    settled = state[:, 1:1 + limp.nq].copy()  # full-physics state: [time, qpos, qvel, ...]
    settled[:, :2] = 0.0
    return settled


class PoseBank:
    """Settled start poses per posture, built once per (model, reset settings) and cached as .npz."""

    def __init__(self, poses: dict[str, np.ndarray]):
        self.poses = poses

    @classmethod
    def load_or_build(cls, robot: RobotDescription, model: mujoco.MjModel, cfg: ResetCfg, nthread: int = 2,
                      seed: int = 0) -> PoseBank:
        key = hashlib.sha1()
        key.update(Path(robot.mjcf_path).read_bytes())
        key.update(json.dumps([asdict(cfg), robot.default_pose.tolist(), seed, _BANK_VERSION]).encode())
        path = cache_dir() / f"posebank-{robot.name}-{key.hexdigest()[:16]}.npz"
        if path.exists():
            try:
                with np.load(path) as z:
                    return cls({p: z[p] for p in POSTURES})
            except (OSError, ValueError, KeyError):
                pass  # a corrupt cache is rebuilt, never trusted
        bank = cls.build(robot, model, cfg, nthread, seed)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".tmp{os.getpid()}.npz")
        np.savez(tmp, **bank.poses)
        os.replace(tmp, path)
        return bank

    @classmethod
    def build(cls, robot: RobotDescription, model: mujoco.MjModel, cfg: ResetCfg, nthread: int,
              seed: int) -> PoseBank:
        rng = np.random.default_rng(seed)
        n = cfg.bank_size_per_posture
        fallen = ("supine", "prone", "left", "right", "arbitrary")
        drops = np.concatenate([_drop_poses(p, n, robot, model, cfg, rng) for p in fallen])
        settled = settle(model, drops, cfg.settle_s, nthread)
        poses = {p: settled[i * n:(i + 1) * n] for i, p in enumerate(fallen)}
        poses["stand"] = standing_qpos(robot, model)[None]
        crouch = _crouch_poses(n, robot, model, cfg, rng)
        poses["crouch"] = settle(model, crouch, cfg.settle_s, nthread, hold=crouch[:, 7:])
        return cls(poses)

    def sample(self, posture: str, rng: np.random.Generator) -> np.ndarray:
        bank = self.poses[posture]
        return bank[rng.integers(len(bank))]
