"""Reward terms of Table I, the three height-based get-up stages, phi(t) of eq. 11 and the adaptive sigma of
Section IV-E. Each term is a plain function of a `RewardInputs`; `REWARD_TERMS` is the table (name, group,
weight) the env sums as eq. 10:  r = w_p r_p + w_m r_m + w_s r_s phi(t) + w_c r_c.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .robot import RobotDescription
from .snapshot import Snapshot

# ---------------------------------------------------------------------------------------------- helpers


def f_tol(x: np.ndarray, bounds: tuple[float, float], margin: float, value_at_margin: float = 0.1) -> np.ndarray:
    """dm_control's `tolerance` with a Gaussian sigmoid (Table I's f_tol, [28]): 1 inside `bounds`, falling to
    `value_at_margin` at `margin` outside them."""
    lo, hi = bounds
    x = np.asarray(x, dtype=np.float64)
    inside = (x >= lo) & (x <= hi)
    if margin == 0:
        return inside.astype(np.float64)
    d = np.where(x < lo, lo - x, x - hi) / margin
    scale = np.sqrt(-2.0 * np.log(value_at_margin))
    return np.where(inside, 1.0, np.exp(-0.5 * (d * scale) ** 2))


def phi(t: np.ndarray, t_target: float = 2.0) -> np.ndarray:
    """Eq. 11 exactly: t/t_target - 1 for 0 < t < t_target, else 1. Negative before t_target, so standing
    earlier than t_target is penalized and rushing up is discouraged."""
    t = np.asarray(t, dtype=np.float64)
    return np.where((t > 0) & (t < t_target), t / t_target - 1.0, 1.0)


def getup_stage_of(base_height: np.ndarray, robot: RobotDescription) -> np.ndarray:
    """Height-based get-up stage (the paper's stages, Section IV-B): 1 on the ground, 2 rising, 3 standing /
    stabilizing. "Get-up stage" because a training stage (rl/presets.py STAGES, `fallrec-train --stage`) is
    something else."""
    return 1 + (base_height >= robot.stage2_base_height).astype(np.int64) \
        + (base_height >= robot.stage3_base_height).astype(np.int64)


@dataclass
class RewardInputs:
    s: Snapshot
    robot: RobotDescription
    action: np.ndarray        # (N, J) policy action a_t
    prev_action: np.ndarray   # a_{t-1}
    prev_action2: np.ndarray  # a_{t-2}
    joint_acc: np.ndarray     # (N, J) finite difference of dq over one policy step
    joint_velocity_limit: float
    base_velocity_limit: float
    sigma: dict[str, float]   # current sigma of each stability term
    errors: dict[str, np.ndarray]  # stability_errors(s, robot), computed once per step
    getup_stage: np.ndarray | None = None   # (N,) get-up stage 1-3 of this step
    foot_velocity: np.ndarray | None = None  # (N, 2, 2) horizontal velocity of the left/right foot, m/s


# ------------------------------------------------------------------------- posture and height (r_p)


def head_height_reward(x: RewardInputs) -> np.ndarray:
    h = x.robot.target_head_height
    return f_tol(x.s.head_height, (h, np.inf), h, 0.1)


def base_orientation_reward(x: RewardInputs) -> np.ndarray:
    return f_tol(x.s.uprightness, (0.99, np.inf), 1.0, 0.05)


# ------------------------------------------------------------------------ motion regularization (r_m)


def hip_deviation_penalty(x: RewardInputs) -> np.ndarray:
    hips = np.abs(x.s.q[:, x.robot.hip_idx])
    return ((hips.max(1) > x.robot.hip_deviation_max) & (hips.min(1) > x.robot.hip_deviation_min)).astype(float)


def foot_orientation_reward(x: RewardInputs) -> np.ndarray:
    up = 0.5 * (x.s.left_foot_up + x.s.right_foot_up)
    return f_tol(up, (0.8, np.inf), 1.0, 0.05)


def foot_displacement_reward(x: RewardInputs) -> np.ndarray:
    base = x.s.base_pos[:, :2]
    d2 = 0.5 * (((x.s.left_foot_pos[:, :2] - base) ** 2).sum(1) + ((x.s.right_foot_pos[:, :2] - base) ** 2).sum(1))
    return np.exp(-2.0 * d2)


def knee_deviation_penalty(x: RewardInputs) -> np.ndarray:
    knees = x.s.q[:, x.robot.knee_idx]
    return ((knees.max(1) > x.robot.knee_deviation_max) & (knees.min(1) < x.robot.knee_deviation_min)).astype(float)


def ankle_parallel_reward(x: RewardInputs) -> np.ndarray:
    heights = np.stack([x.s.left_foot_height, x.s.right_foot_height], 1)
    return (heights.var(1) < x.robot.ankle_parallel_var).astype(float)


def foot_distance_penalty(x: RewardInputs) -> np.ndarray:
    # Table I lists f_tol(d^2, [0, 0.4], 0.3, 0.05) with weight -10; read literally that is a constant -10 for
    # every sane stance, so we penalize leaving the tolerance band: 1 - f_tol.
    d2 = ((x.s.left_foot_pos - x.s.right_foot_pos) ** 2).sum(1)
    return 1.0 - f_tol(d2, (0.0, 0.4), 0.3, 0.05)


# ------------------------------------------------------- stability stand-up (r_s), adaptive sigma


def stability_errors(s: Snapshot, r: RobotDescription) -> dict[str, np.ndarray]:
    """Squared tracking errors of the stability terms; exp(-error / sigma) is each term's reward."""
    q_left, q_right = s.q[:, r.left_idx], s.q[:, r.right_idx] * r.mirror_sign
    return {
        "base_angular_velocity": (s.gyro[:, :2] ** 2).sum(1),
        "base_linear_velocity": s.base_linvel[:, 2] ** 2,
        "base_height": (s.base_height - r.target_base_height) ** 2,
        "body_posture": ((s.q - r.default_pose) ** 2).sum(1),
        "body_deviation": ((q_left - q_right) ** 2).sum(1),
    }


# Table I's sigmas: the initial values of the adaptive tracking factor.
STABILITY_SIGMA0 = {"base_angular_velocity": 0.5, "base_linear_velocity": 0.2, "base_height": 0.05,
                    "body_posture": 10.0, "body_deviation": 0.5}


def _stability_term(name: str) -> Callable[[RewardInputs], np.ndarray]:
    def term(x: RewardInputs) -> np.ndarray:
        return np.exp(-x.errors[name] / x.sigma[name])

    term.__name__ = f"{name}_reward"
    return term


# ------------------------------------------------------------------------------ regularization (r_c)


def joint_acceleration_penalty(x: RewardInputs) -> np.ndarray:
    return (x.joint_acc ** 2).sum(1)


def action_rate_penalty(x: RewardInputs) -> np.ndarray:
    return ((x.action - x.prev_action) ** 2).sum(1)


def action_smoothness_penalty(x: RewardInputs) -> np.ndarray:
    return ((x.action - 2 * x.prev_action + x.prev_action2) ** 2).sum(1)


def torque_penalty(x: RewardInputs) -> np.ndarray:
    return (x.s.tau ** 2).sum(1)


def joint_power_penalty(x: RewardInputs) -> np.ndarray:
    return np.abs(x.s.dq * x.s.tau).sum(1)


def joint_velocity_penalty(x: RewardInputs) -> np.ndarray:
    return (x.s.dq ** 2).sum(1)


def joint_position_limit_penalty(x: RewardInputs) -> np.ndarray:
    lo, hi = x.robot.joint_range[:, 0], x.robot.joint_range[:, 1]
    return (np.clip(lo - x.s.q, 0, None) + np.clip(x.s.q - hi, 0, None)).sum(1)


def joint_velocity_limit_penalty(x: RewardInputs) -> np.ndarray:
    # The velocity-constraint curriculum (Section IV-C-3) moves this limit from loose to safe.
    return np.clip(np.abs(x.s.dq) - x.joint_velocity_limit, 0, None).sum(1)


def standing_foot_speed_penalty(x: RewardInputs) -> np.ndarray:
    """Sum over both feet of the squared horizontal foot speed, in stage III only (not in Table I). Why: in stage
    III the motion terms (foot displacement, foot distance) are off and the stability terms see only base height,
    tilt rates, vertical base velocity and joint pose, so the steps a robot takes to catch itself after rising
    cost nothing (issue 26: 15-20 cm of catch steps after the first stand). Weight 0 by default (the paper's
    reward); the `smooth` stage switches it on."""
    if x.foot_velocity is None or x.getup_stage is None:
        return np.zeros(len(x.action))
    return np.where(x.getup_stage == 3, (x.foot_velocity ** 2).sum((1, 2)), 0.0)


def stance_width_penalty(x: RewardInputs) -> np.ndarray:
    """Metres by which the feet stand further apart (horizontally) than the robot's `stance_width_max`, weighted
    by how far the base has risen from the stage-II height (0) to the stage-III height (1). Not in Table I. Why
    (issue 26): the shipped policy meets the stand criteria in a 42 cm split and closes it in quick steps
    afterwards; a price that starts at stage III (`standing_foot_speed`) comes once the split is there, so this
    one rises with the base: lying and sitting splits stay free, rising in one does not. Weight 0 by default (the
    paper's reward); the `stance` stage switches it on."""
    d = np.linalg.norm(x.s.left_foot_pos[:, :2] - x.s.right_foot_pos[:, :2], axis=1)
    return rising_split(d, x.s.base_height, x.robot)


def rising_split(feet_apart: np.ndarray, base_height: np.ndarray, robot: RobotDescription) -> np.ndarray:
    """Metres of `feet_apart` beyond the robot's `stance_width_max`, times how far the base has risen from the
    stage-II height (0) to the stage-III height (1): the price of `stance_width_penalty` and of the planner's
    `stance_width` cost term, on any array shape."""
    lo, hi = robot.stage2_base_height, robot.stage3_base_height
    risen = np.clip((base_height - lo) / (hi - lo), 0.0, 1.0)
    return np.clip(feet_apart - robot.stance_width_max, 0.0, None) * risen


def base_velocity_limit_penalty(x: RewardInputs) -> np.ndarray:
    # The curriculum's "base velocity limit"; not a row of Table I, weighted like the joint-velocity limit.
    return np.clip(np.linalg.norm(x.s.base_linvel, axis=1) - x.base_velocity_limit, 0, None)


# ----------------------------------------------------------------------------------------- the table


@dataclass(frozen=True)
class RewardTerm:
    name: str
    group: str        # posture | motion | stability | regularization
    weight: float
    fn: Callable[[RewardInputs], np.ndarray]


REWARD_TERMS: tuple[RewardTerm, ...] = (
    RewardTerm("head_height", "posture", 1.0, head_height_reward),
    RewardTerm("base_orientation", "posture", 1.0, base_orientation_reward),
    RewardTerm("hip_deviation", "motion", -5.0, hip_deviation_penalty),
    RewardTerm("foot_orientation", "motion", 10.0, foot_orientation_reward),
    RewardTerm("foot_displacement", "motion", 2.5, foot_displacement_reward),
    RewardTerm("knee_deviation", "motion", -0.25, knee_deviation_penalty),
    RewardTerm("ankle_parallel", "motion", 10.0, ankle_parallel_reward),
    RewardTerm("foot_distance", "motion", -10.0, foot_distance_penalty),
    RewardTerm("base_angular_velocity", "stability", 10.0, _stability_term("base_angular_velocity")),
    RewardTerm("base_linear_velocity", "stability", 10.0, _stability_term("base_linear_velocity")),
    RewardTerm("base_height", "stability", 10.0, _stability_term("base_height")),
    RewardTerm("body_posture", "stability", 10.0, _stability_term("body_posture")),
    RewardTerm("body_deviation", "stability", 5.0, _stability_term("body_deviation")),
    RewardTerm("joint_acceleration", "regularization", -2.5e-7, joint_acceleration_penalty),
    RewardTerm("action_rate", "regularization", -0.01, action_rate_penalty),
    RewardTerm("action_smoothness", "regularization", -0.01, action_smoothness_penalty),
    RewardTerm("torques", "regularization", -2.5e-6, torque_penalty),
    RewardTerm("joint_power", "regularization", -2.5e-5, joint_power_penalty),
    RewardTerm("joint_velocity", "regularization", -1e-3, joint_velocity_penalty),
    RewardTerm("joint_position_limits", "regularization", -100.0, joint_position_limit_penalty),
    RewardTerm("joint_velocity_limits", "regularization", -1.0, joint_velocity_limit_penalty),
    RewardTerm("base_velocity_limits", "regularization", -1.0, base_velocity_limit_penalty),
    RewardTerm("standing_foot_speed", "regularization", 0.0, standing_foot_speed_penalty),
    RewardTerm("stance_width", "regularization", 0.0, stance_width_penalty),
)

# Get-up stages in which each group is active (Section IV-B).
GROUP_GETUP_STAGES = {"posture": (1, 2, 3), "motion": (1, 2), "stability": (3,), "regularization": (1, 2, 3)}


class AdaptiveSigma:
    """Adaptive tracking factor (Section IV-E, after PBHC [10]).

    PBHC's bilevel optimum sets sigma* to the mean tracking error of the converged policy. We track it online:
    sigma_k <- clip(EMA of the mean squared error of term k over stage-III robots, [min_fraction*sigma0, sigma0]).
    So sigma starts at Table I's value and tightens as the policy tracks better, never below the bound.
    """

    def __init__(self, rate: float, min_fraction: float, enabled: bool):
        self.enabled, self.rate, self.min_fraction = enabled, rate, min_fraction
        self.error_ema = dict(STABILITY_SIGMA0)
        self.sigma = dict(STABILITY_SIGMA0)

    def update(self, errors: dict[str, np.ndarray], standing: np.ndarray) -> None:
        if not self.enabled or not standing.any():
            return
        for k, e in errors.items():
            self.error_ema[k] += self.rate * (float(e[standing].mean()) - self.error_ema[k])
            s0 = STABILITY_SIGMA0[k]
            self.sigma[k] = float(np.clip(self.error_ema[k], self.min_fraction * s0, s0))

    def state_dict(self) -> dict:
        return {"error_ema": dict(self.error_ema), "sigma": dict(self.sigma)}

    def load_state_dict(self, d: dict) -> None:
        self.error_ema, self.sigma = dict(d["error_ema"]), dict(d["sigma"])
