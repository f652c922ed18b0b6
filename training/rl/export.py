"""Export: a trained actor as policy.pt (actor, estimator, normalizer, metadata) and policy.onnx with the deployment
metadata (docs/deploy.md), from a Trainer or from any training checkpoint. Evaluation imports this, not the
trainer."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

from fallrec.training.rl.policy_io import (
    TRAIN_FORMAT,
    export_onnx,
    load_state_checked,
    read_checkpoint,
    save_policy,
)
from fallrec.training.rl.ppo import MoEPPO
from fallrec.training.rl.presets import Preset, saved_preset
from fallrec.training.sim.config import env_cfg_from_overrides


def default_env_factory(env_cfg, num_envs: int, seed: int):
    """The env a preset trains on: FallRecoveryEnv, or HostEnv for the `host` preset (imported when first used)."""
    from fallrec.training.sim.host_env import make_env

    return make_env(env_cfg, num_envs=num_envs, seed=seed)


def policy_metadata(env, preset: Preset) -> dict[str, Any]:
    """Everything a deployment needs besides the weights (ONNX metadata and policy.pt). `obs_spec`, `action_spec`,
    `physics`, `success` and `fallen_starts` (metadata_version 2) are the conventions of docs/deploy.md, which
    examples/deploy_onnx.py reads to run the ONNX in plain MuJoCo; each is versioned on its own."""
    from fallrec.training.sim.resets import DROP_HEIGHT_M, FALLEN_POSTURES, POSTURE_ROTATION

    robot, cfg = env.robot, env.cfg
    joints = list(robot.joint_names)
    n, history, frame = robot.num_joints, preset.policy.history_len, preset.policy.proprio_dim
    terms = [  # one frame of the history, in this order; sensors are the MJCF's <sensor> names
        {"name": "joint_pos_minus_default", "size": n, "unit": "rad", "sensors": [f"q_{j}" for j in joints],
         "value": "q - default_pose"},
        {"name": "joint_vel", "size": n, "unit": "rad/s", "sensors": [f"dq_{j}" for j in joints], "value": "dq"},
        {"name": "previous_action", "size": n, "unit": "raw action", "sensors": [],
         "value": "the clipped raw action of the last policy step (before action_scale)"},
        {"name": "base_angular_velocity", "size": 3, "unit": "rad/s", "frame": "base", "sensors": ["imu_gyro"],
         "value": "gyro of the imu site (axes of the base body)"},
        {"name": "projected_gravity", "size": 3, "unit": "1", "frame": "base", "sensors": ["imu_quat"],
         "world_vector": [0.0, 0.0, -1.0],
         "value": "R^T @ world_vector, R the base->world rotation of imu_quat (w, x, y, z); [2] = -uprightness"},
    ]
    if sum(t["size"] for t in terms) != frame:
        raise ValueError(f"obs_spec terms sum to {sum(t['size'] for t in terms)}, the policy's frame is {frame}")
    r, rz = cfg.resets, cfg.randomization
    target = "default_pose" if cfg.action.mode == "default_offset" else "q"
    # HoST (the `host` preset) trains with an action rescale beta that its curriculum lowers and runs at its
    # evaluation beta (sim/host_env.py), which the deployed scale includes.
    action_scale = cfg.action.scale * (cfg.host.eval_action_rescale if cfg.host.enabled else 1.0)
    return {
        "metadata_version": 2,  # 1: up to obs_layout; 2: + physics, obs_spec, action_spec, success, fallen_starts
        "robot": robot.name,
        "joint_names": joints,
        "kp": [float(x) for x in robot.kp],
        "kd": [float(x) for x in robot.kd],
        "default_pose": [float(x) for x in robot.default_pose],
        "action_scale": float(action_scale),
        "action_mode": cfg.action.mode,
        "action_clip": float(cfg.action.clip),
        "policy_dt": float(env.step_dt),
        "obs_layout": {
            "policy": {
                "shape": [history * frame],
                "history": history,
                "order": "oldest first, newest last",
                "proprio": [["joint_pos_minus_default", 10], ["joint_vel", 10], ["previous_action", 10],
                            ["base_angular_velocity", 3], ["projected_gravity", 3]],
            },
        },
        "physics": {
            "version": 1,
            "dt": float(env.step_dt) / cfg.decimation,  # s per mj_step (the MJCF's timestep)
            "substeps": cfg.decimation,  # mj_step calls per policy step, all with the same ctrl
            "policy_dt": float(env.step_dt),
            # the env steps each policy step as one mujoco.rollout call, which starts the constraint solver from
            # qacc_warmstart = 0 (simulation only; matters for reproducing training's trajectories exactly)
            "solver_warmstart": "zero_each_policy_step",
        },
        "obs_spec": {
            "version": 1,
            "input": "obs",
            "shape": [history * frame],
            "dtype": "float32",
            "normalization": "in_graph",  # the running mean/std of training are inside the graph: feed raw values
            "history": {
                "frames": history,
                "frame_size": frame,
                "order": "oldest_first",  # obs[k * frame_size:(k + 1) * frame_size] is frame k; the last is newest
                "init": "repeat_first_frame",  # at a start every frame is the start state's frame...
                # ... with this (unclipped) previous action: the one whose target is the start pose
                "init_previous_action": "(q - default_pose) / action_scale" if target == "default_pose" else "zero",
                "update": "after each policy step: drop the oldest frame, append the new one",
            },
            "sensor_timing": "sensordata as left by the policy step's last mj_step (computed in its forward pass, "
                             "i.e. at the state before that substep's integration); at a start: after mj_forward",
            "terms": terms,
        },
        "action_spec": {
            "version": 1,
            "output": "actions",
            "size": n,  # in joint_names order
            "nonfinite": "zero",  # NaN and +-inf become 0 before the clip
            "clip": float(cfg.action.clip),  # |a| <= clip, on the raw output, before scaling
            "target": f"clip({target} + action_scale * a, joint_range)",
            "joint_range": [[float(lo), float(hi)] for lo, hi in robot.joint_range],
            "hold": "the target is the ctrl of every substep of the policy step (MuJoCo position actuators: "
                    "tau = kp (target - q) - kd dq, clamped to +-torque_limit)",
            "torque_limit": float(robot.torque_limit),
            "trained_latency_s": {"action": list(rz.action_latency_s) if rz.enabled and rz.action_latency_s else
                                  [0.0, 0.0],
                                  "obs": list(rz.obs_latency_s) if rz.enabled and rz.obs_latency_s else [0.0, 0.0]},
        },
        "success": {
            "version": 1,
            "base_height_sensor": "base_pos",  # the imu site; base height = it projected on the ground normal
            "base_height": "base_pos . ground_normal (ground planes pass through the origin); flat ground: z",
            "uprightness": "-projected_gravity[2] (1 upright, 0 lying)",
            "standing": {"base_height_min": float(robot.stand_base_height),
                         "uprightness_min": float(robot.stand_uprightness)},
            "fallen_base_height_below": float(robot.stage2_base_height),
            "trial_s": 10.0,  # fallrec-eval's trial without pushes (EvalCfg.episode_seconds)
            "rule": "success = standing at some policy step and not fallen at any later step of the trial; "
                    "time to stand = (index of the first standing step + 1) * policy_dt",
        },
        "fallen_starts": {
            "version": 1,
            "postures": {p: {"axis": list(POSTURE_ROTATION[p][0]), "angle_rad": float(POSTURE_ROTATION[p][1])}
                         for p in FALLEN_POSTURES},
            "orientation": "yaw(U(-pi, pi)) * tilt(axis ~ N(0, I3), angle ~ U(0, orientation_noise_rad)) * "
                           "posture(axis, angle_rad)",
            "orientation_noise_rad": float(r.orientation_noise_rad),
            "random_yaw": bool(r.base_yaw),
            "joints": "clip(default_pose * U(joint_scale) + U(joint_offset_rad), joint_range), per joint",
            "joint_scale": list(r.joint_scale) if r.joint_scale else [1.0, 1.0],
            "joint_offset_rad": list(r.joint_offset_rad) if r.joint_offset_rad else [0.0, 0.0],
            "drop_height_m": DROP_HEIGHT_M,  # base z before the settle, x = y = 0, at rest
            "settle_s": float(r.settle_s),
            "settle": "limp (actuator gain and bias zero, joint damping kept), then base x, y = 0 and qvel = 0",
        },
        "preset": preset.name,
        "n_experts": preset.policy.num_experts if preset.policy.kind == "moe" else 0,
        "policy_kind": preset.policy.kind,
    }


def write_policy(out_dir: Path, actor, env, preset: Preset, iteration: int,
                 averaged_from: list[int] | None = None) -> None:
    """policy.pt (actor + estimator + normalizer + metadata) and policy.onnx of `actor` into out_dir."""
    from fallrec.training.rl.policy import DeterministicPolicy

    metadata = policy_metadata(env, preset)
    metadata["iteration"] = iteration
    if averaged_from:
        metadata["averaged_from"] = averaged_from
    save_policy(out_dir / "policy.pt", actor, metadata)
    export_onnx(out_dir / "policy.onnx", DeterministicPolicy.from_actor(actor), metadata)


def export_checkpoint(checkpoint: str | os.PathLike, out_dir: str | os.PathLike,
                      env_factory: Callable = default_env_factory) -> Path:
    """Write policy.pt and policy.onnx of a training checkpoint (any model_<it>.pt) into out_dir, as its run
    would have on finishing there; the networks and metadata come from the checkpoint's own run settings."""
    data = read_checkpoint(checkpoint, TRAIN_FORMAT)
    preset = saved_preset(data.get("run"), checkpoint)
    env = env_factory(env_cfg_from_overrides(preset.env_overrides), 1, 0)
    try:
        alg = MoEPPO.build(env.get_observations(), 1, env.num_actions, preset.policy, preset.algo,
                           preset.critic_hidden, "cpu")
        load_state_checked(alg.actor, data["alg"]["actor_state_dict"], f"{checkpoint} (actor)")
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        averaged_from = [source["iteration"] for source in data.get("averaged_from", [])]
        write_policy(out, alg.actor, env, preset, data["iteration"], averaged_from)
    finally:
        if hasattr(env, "close"):
            env.close()
    return out / "policy.pt"
