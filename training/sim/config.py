"""Typed configuration of the fall-recovery environment. Defaults are the paper's values (Sections IV-B,
IV-C, IV-F, Table I); a range set to None switches that randomization off."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

Range = tuple[float, float]

# One frame of proprioception (o_t of Section IV-A-1, in env._proprio's order): joint positions - default (10),
# joint velocities (10), previous action (10), base angular velocity (3), projected gravity (3).
PROPRIO_DIM = 36

# Every initial posture an env reset knows (resets.py builds them; ResetCfg.postures picks the fallen ones).
POSTURES = ("supine", "prone", "left", "right", "arbitrary", "stand", "crouch")
# The RandomizationCfg ranges of the physical parameters (None switches one off).
RANGE_FIELDS = ("base_mass_delta_kg", "link_mass_scale", "com_offset_m", "motor_strength", "kp_scale", "kd_scale",
                "friction", "restitution", "action_latency_s", "obs_latency_s")


@dataclass
class ActionCfg:
    # "default_offset": target = default_pose + scale * a.  "current_offset" (HoST): target = q + scale * a.
    # We keep default_offset: a zero action holds the standing pose. Measured on the assisted-rising probe (docs/sim.md,
    # "Actions"): default_offset 9 % -> 58 % success in 60 iterations, current_offset 0 % -> 0 %.
    mode: str = "default_offset"
    scale: float = 0.5
    clip: float = 6.0  # |a| clip before scaling; targets are also clipped to the joint range


@dataclass
class RewardCfg:
    # Group weights of eq. 10 (Table I).
    posture_weight: float = 0.55
    motion_weight: float = 0.2
    stability_weight: float = 0.2
    regularization_weight: float = 0.05
    # Table I read literally lets a robot lying still earn 0.2 * (10 + 10 + 2.5) = 4.5/s of motion reward (feet
    # flat, parallel, under the base) against ~0.1/s of posture reward, and PPO settled there (our first run:
    # 125 iterations, head-height reward falling 0.50 -> 0.11/s, motion 3.7/s). Dividing r_m by the sum of its
    # positive weights (22.5) keeps it a shaping term (<= 1) below the posture and stand-up rewards.
    normalize_motion: bool = True
    use_phi: bool = True              # eq. 11 time factor on the stability terms ("no-phi" ablation)
    t_target_s: float = 2.0
    adaptive_sigma: bool = True       # Section IV-E ("no-adaptive" ablation keeps Table I's initial sigma)
    sigma_ema_rate: float = 0.002     # per policy step, over the stage-III robots of the batch
    sigma_min_fraction: float = 0.1   # sigma is kept in [fraction * sigma0, sigma0]
    scale_by_dt: bool = True          # r * dt, the legged_gym/HoST convention, keeps returns O(10)
    term_weight_overrides: dict[str, float] = field(default_factory=dict)


@dataclass
class CurriculumCfg:
    posture_curriculum: bool = True   # eq. 12: p_i proportional to 1 / mean standing height of posture i
    posture_height_ema: float = 0.05  # per finished episode
    assist_force: bool = True         # upward pull at the head, withdrawn as the robot succeeds
    # The paper applies the force "when the torso is near vertical". With the force at the base and a 0.7
    # threshold our first run never got a lying robot there (0 % success, head-height reward flat over 2 M
    # samples), so it pulls at the head and, by default, in every posture (-1 = always), 0.4 of body weight.
    # (A 64-robot probe from supine/prone, no randomization: 0.45 -> 0 % success after 60 iterations, 0.5 -> 9 %
    # to 70 %; the shipped run uses 0.4, its success rose 0 -> 33 % in 600 iterations.)
    assist_force_init: float = 0.4    # fraction of the robot's weight
    assist_uprightness: float = -1.0  # applied when -g_z (torso uprightness) is above this
    assist_decay: float = 0.9         # multiplied in when the success rate of a window is above threshold
    assist_removed_below: float = 0.02
    velocity_curriculum: bool = True  # joint/base velocity limits from loose to safe
    velocity_tighten_step: float = 0.1
    success_threshold: float = 0.6    # success rate of an update window that advances the curricula
    # Training schedule (curriculum.TrainingSchedule): every aid is gone and every randomization at its full
    # range by these PPO iterations; None switches that part off (assist: gated decay only; ramp: full at once).
    assist_zero_iteration: int | None = 3000
    ramp_full_iteration: int | None = 1500
    ramp_start_scale: float = 0.25
    window_episodes: int = 256        # finished episodes per curriculum update


@dataclass
class RandomizationCfg:
    enabled: bool = True
    base_mass_delta_kg: Range | None = (-2.0, 2.0)
    link_mass_scale: Range | None = (0.95, 1.05)
    com_offset_m: Range | None = (-0.04, 0.04)
    motor_strength: Range | None = (0.9, 1.1)
    kp_scale: Range | None = (0.8, 1.2)
    kd_scale: Range | None = (0.8, 1.2)
    friction: Range | None = (0.1, 1.0)
    restitution: Range | None = (0.0, 1.0)
    push_mps: float | None = 0.5      # max horizontal velocity change of a push
    push_interval_s: Range = (2.0, 4.0)
    action_latency_s: Range | None = (0.0, 0.04)
    obs_latency_s: Range | None = (0.0, 0.04)


@dataclass
class ResetCfg:
    # Fallen postures the curriculum samples; "arbitrary" and "stand" are mixed in with fixed fractions.
    postures: tuple[str, ...] = ("supine", "prone", "left", "right")
    # Standing and crouched starts keep balance data in every batch: a learner fed mostly lying robots lost the
    # ability to balance (docs/history.md, "The learner: why PPO dropped standing robots"); crouched starts are
    # the last phase of a get-up (feet on the ground, knees bent up to a deep squat), the first rung of reversing
    # the task.
    arbitrary_fraction: float = 0.1
    stand_fraction: float = 0.15
    crouch_fraction: float = 0.25
    # Drop-and-settle of the pose bank (initial-condition randomization of Section IV-F).
    joint_offset_rad: Range | None = (-0.2, 0.2)
    joint_scale: Range | None = (0.8, 1.2)
    orientation_noise_rad: float = 0.3
    base_yaw: bool = True             # random heading (base pose perturbation)
    settle_s: float = 1.0
    bank_size_per_posture: int = 512


@dataclass
class GetupStartCfg:
    """Reverse curriculum on recorded get-ups (planner/getups.py records them with the privileged planner):
    a `fraction` of resets starts from a state along one, drawn from its last `depth` part (each ends in a
    quiet stand). Depth grows by `depth_step` each time the success of these starts over `window_episodes` exceeds
    `success_threshold`, until episodes start from the fallen pose itself (depth 1): no crane is ever needed."""
    fraction: float = 0.0
    path: str | None = None           # .npz; None: assets/getups/<robot>.npz
    depth_init: float = 0.1
    depth_step: float = 0.1
    success_threshold: float = 0.6
    window_episodes: int = 128


@dataclass
class StuckReplayCfg:
    """Replay of stuck starts (curriculum.StuckReplay): episodes that start fallen on flat ground and time out
    without ever standing are recorded (start pose, posture and every randomized parameter, also from the probe,
    which only reads); a `fraction` of later fallen-posture resets (never the probe's) restarts from one of the
    last `capacity` records. Why: the trained policy's failures are mostly robots stuck still under the hardest
    randomization draws (base CoM offset, payload), which uniform sampling shows it in a few % of episodes."""
    fraction: float = 0.0
    capacity: int = 1024
    min_records: int = 32             # replay starts once this many are recorded
    # Record stuck starts on a slope too, where the friction lets a foot rest on it (mu >= tan slope; below, no
    # controller can stand still there). Off: only flat ground is recorded, so replayed starts are flat.
    record_slopes: bool = False


@dataclass
class HostCfg:
    """HoST (Huang et al., RSS 2025) on this env, the `host` preset's (sim/host_env.py, sim/host_rewards.py): its
    four reward groups, its vertical pull force and its action-rescale curriculum. Values are HoST's Unitree G1
    ground config (legged_gym/envs/g1/g1_config_ground.py), forces as fractions of the robot's weight so that they
    carry over to our 7 kg robot."""
    enabled: bool = False
    # Upward force on the base while the torso is near upright (host_ground.py `step`: applied where projected
    # gravity z < -0.8): G1's curriculum.force, 100 N on each of its two torso bodies, over its 34.1 kg.
    pull_force_fraction: float = 0.6
    pull_force_step: float = 0.12     # lowered by 2 x 20 N (host_ground.py `update_force_curriculum`) ...
    pull_uprightness: float = 0.8
    # ... for the robots ending an episode when their mean head height (above the feet) is above this fraction of
    # the target head height (G1: threshold_height 0.9 m of target_head_height 1 m).
    head_threshold_fraction: float = 0.9
    # beta: PD target = q + beta * action.scale * a (G1: action_scale 1, control.action_scale), lowered with the
    # force by 0.02 down to 0.25 (`update_force_curriculum`); HoST evaluates at 0.25 (scripts/eval/eval_ground.py).
    action_rescale_init: float = 1.0
    action_rescale_step: float = 0.02
    action_rescale_min: float = 0.25
    eval_action_rescale: float = 0.25


@dataclass
class TerrainCfg:
    slope_fraction: float = 0.3       # fraction of robots on a slope, the rest on flat ground
    slope_deg: Range = (0.0, 15.0)


@dataclass
class TerminationCfg:
    # End the episode of a robot that has stood and falls back below `cut_base_height` (training only: trials,
    # TRIAL_ENV, keep every robot in its trial). See FallRecoveryEnv._fell_after_standing.
    fall_after_stand: bool = True
    # m. Not the success rule's "fallen" (trials.StandCriteria.fallen_base_height, the robot's stage-II height,
    # 0.16 m for biped10: body back on the ground), but a higher line: every fall crosses it first, so training
    # ends a falling episode no later than a trial would count the fall, and also on a dip to 0.16-0.2 m, which
    # the success rule forgives.
    cut_base_height: float = 0.2
    # Subtracted from the reward of the step on which such a robot falls (its episode's last). 0: the fall costs
    # only the standing reward it forgoes (the paper's rewards). The `polish` stage (rl/presets.py) raises it.
    fall_penalty: float = 0.0


@dataclass
class EnvCfg:
    robot: str = "biped10"
    episode_s: float = 6.0
    decimation: int = 4               # physics steps (the robot MJCF's timestep) per policy step: 200 Hz -> 50 Hz
    history: int = 15
    nthread: int = 2
    unstable_qvel: float = 500.0      # |qvel| above this (or non-finite) = unstable robot, reset and counted
    # Fraction of robots that always run the real task (FallRecoveryEnv.probe); training presets use 1/8.
    probe_fraction: float = 0.0
    action: ActionCfg = field(default_factory=ActionCfg)
    rewards: RewardCfg = field(default_factory=RewardCfg)
    curriculum: CurriculumCfg = field(default_factory=CurriculumCfg)
    randomization: RandomizationCfg = field(default_factory=RandomizationCfg)
    resets: ResetCfg = field(default_factory=ResetCfg)
    terrain: TerrainCfg = field(default_factory=TerrainCfg)
    termination: TerminationCfg = field(default_factory=TerminationCfg)
    getup_starts: GetupStartCfg = field(default_factory=GetupStartCfg)
    stuck_replay: StuckReplayCfg = field(default_factory=StuckReplayCfg)
    host: HostCfg = field(default_factory=HostCfg)  # the `host` preset (HoST); off otherwise

    def validate(self) -> None:
        if not 0.0 <= self.probe_fraction < 1.0:
            raise ValueError(f"probe_fraction must lie in [0, 1), got {self.probe_fraction}")
        if self.termination.fall_penalty < 0:
            raise ValueError(f"termination.fall_penalty must be >= 0 (a cost), got {self.termination.fall_penalty}")
        fractions = (self.resets.arbitrary_fraction, self.resets.stand_fraction, self.resets.crouch_fraction,
                     self.getup_starts.fraction)
        if min(fractions) < 0 or sum(fractions) > 1 + 1e-9:
            raise ValueError("resets: arbitrary/stand/crouch and getup_starts fractions must be >= 0 and sum to "
                             f"<= 1, got {fractions}")
        g = self.getup_starts
        if not (0.0 < g.depth_init <= 1.0 and 0.0 < g.depth_step <= 1.0 and g.window_episodes >= 1):
            raise ValueError(f"getup_starts: depth_init and depth_step must lie in (0, 1], window_episodes >= 1, "
                             f"got {g.depth_init}, {g.depth_step}, {g.window_episodes}")
        sr = self.stuck_replay
        if not (0.0 <= sr.fraction <= 1.0 and sr.capacity >= 1 and 1 <= sr.min_records <= sr.capacity):
            raise ValueError(f"stuck_replay: fraction must lie in [0, 1] and 1 <= min_records <= capacity, got "
                             f"{sr.fraction}, {sr.min_records}, {sr.capacity}")
        if self.episode_s <= 0 or self.decimation < 1 or self.history < 1 or self.nthread < 1:
            raise ValueError("episode_s, decimation, history and nthread must be positive")
        if self.action.mode not in ("default_offset", "current_offset"):
            raise ValueError(f"action.mode must be 'default_offset' or 'current_offset', got {self.action.mode!r}")
        for p in self.resets.postures:
            if p not in POSTURES:
                raise ValueError(f"unknown posture {p!r}; known: {', '.join(POSTURES)}")
        r = self.randomization
        for name in RANGE_FIELDS:
            rng = getattr(r, name)
            if rng is not None and not rng[0] <= rng[1]:
                raise ValueError(f"randomization.{name}: low {rng[0]} > high {rng[1]}")
        for name, lo in (("friction", 0.0), ("restitution", 0.0), ("action_latency_s", 0.0),
                         ("obs_latency_s", 0.0), ("motor_strength", 0.0), ("kp_scale", 0.0)):
            rng = getattr(r, name)
            if rng is not None and rng[0] < lo:
                raise ValueError(f"randomization.{name} must be >= {lo}, got {rng}")
        if r.restitution is not None and r.restitution[1] > 1.0:
            raise ValueError(f"randomization.restitution must lie in [0, 1], got {r.restitution}")
        from .robot import physics_timestep

        max_latency = 2 * self.decimation * physics_timestep(self.robot)
        for name in ("action_latency_s", "obs_latency_s"):
            rng = getattr(r, name)
            if rng is not None and rng[1] > max_latency + 1e-9:
                raise ValueError(f"randomization.{name} up to {max_latency:.3f} s is supported, got {rng}")
        if not 0.0 <= self.terrain.slope_deg[0] <= self.terrain.slope_deg[1] <= 45.0:
            raise ValueError(f"terrain.slope_deg must satisfy 0 <= low <= high <= 45, got {self.terrain.slope_deg}")


# Trials outside training (evaluation, the planner bench, the viewer and its stress test), on top of EnvCfg(): no
# timeouts (a trial ends when its loop stops), no assist force, no training pushes, no episode cut after a fall
# (the success rule judges falls), flat ground. Each caller adds its own on top, through env_cfg_from_overrides.
TRIAL_ENV: dict[str, Any] = {
    "episode_s": 1e7,
    "curriculum.assist_force": False,
    "randomization.push_mps": None,
    "termination.fall_after_stand": False,
    "terrain.slope_fraction": 0.0,
}


# Policy metadata key (rl/export.py `policy_metadata`, in every policy.pt / ONNX) -> EnvCfg field: the robot and
# action mapping a policy was trained with, which its trials must use.
POLICY_ENV_FIELDS: dict[str, str] = {"robot": "robot", "action_scale": "action.scale", "action_mode": "action.mode",
                                     "action_clip": "action.clip"}


def trial_env_cfg(metadata: dict[str, Any], overrides: dict[str, Any] | None = None) -> EnvCfg:
    """The one way to configure trials of a policy: TRIAL_ENV, then the policy's robot and action mapping from its
    metadata (POLICY_ENV_FIELDS; keys it lacks keep EnvCfg's defaults), then the caller's dotted overrides.
    fallrec-eval and the trainer's check (rl/check.py) both build their envs here."""
    fields = {f: metadata[key] for key, f in POLICY_ENV_FIELDS.items() if key in metadata}
    return env_cfg_from_overrides({**TRIAL_ENV, **fields, **(overrides or {})})


def env_cfg_from_overrides(overrides: dict[str, Any]) -> EnvCfg:
    """EnvCfg() with dotted-path overrides (e.g. "rewards.use_phi"): the one way to build an EnvCfg that is not
    the default (training presets, TRIAL_ENV); an unknown path is an error."""
    cfg = EnvCfg()
    for path, value in overrides.items():
        *parents, leaf = path.split(".")
        target = cfg
        for part in parents:
            target = getattr(target, part, None)
        if target is None or not hasattr(target, leaf):
            raise ValueError(f"EnvCfg has no field {path!r}")
        setattr(target, leaf, value)
    return cfg
