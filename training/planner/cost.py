"""The planner's objective: small named, weighted terms of the rolled-out trajectory (MJPC residual style).

Every term has two weights, one for getting up and one for holding, mixed per time step by a smooth
standing blend in [0, 1] (0 lying, 1 standing by env.standing()'s thresholds). Getting up pays for the head
below the standing head height, the base away from the nominal base height (two-sided, so a plan that jumps or
bounces costs as much as one that crouches), torso tilt and the distance of the base's capture point from the
feet (where the base would come to rest at its speed, so a stand drifting off its feet costs before it tips);
holding adds velocities, feet on the ground, the default pose and default joint targets, and a flat price on
not standing keeps a stand that still moves cheaper than a squat. So a plan is paid first to rise and, once
near standing, to go quiet in the default pose, with no switch anywhere for the sampler to trip over.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, fields

import numpy as np

from fallrec.training.sim.rewards import rising_split
from fallrec.training.sim.robot import RobotDescription
from fallrec.training.sim.snapshot import SensorLayout, projected_gravity

GRAVITY = 9.81  # m/s^2


@dataclass
class HorizonFeatures:
    """Rolled-out quantities at every control step of every candidate: arrays are (B, T, ...)."""

    q: np.ndarray
    dq: np.ndarray
    base_height: np.ndarray
    head_height: np.ndarray
    uprightness: np.ndarray
    base_linvel: np.ndarray
    gyro: np.ndarray
    # Horizontal distance from the midpoint of the feet to the base's capture point (base + v sqrt(h / g)), m.
    capture_over_feet: np.ndarray
    feet_height: np.ndarray       # (B, T, 2) above the robot's ground
    targets: np.ndarray           # (B, T, J) joint targets the candidate applied
    feet_apart: np.ndarray | None = None  # (B, T) distance between the feet along the ground, m

    @classmethod
    def from_sensors(cls, sensors: np.ndarray, layout: SensorLayout, normal: np.ndarray,
                     targets: np.ndarray) -> HorizonFeatures:
        n = normal[:, None, :]

        def height(p: np.ndarray) -> np.ndarray:  # ground planes pass through the origin
            return np.einsum("btk,bk->bt", p, normal)

        base, lf, rf = (sensors[..., s] for s in (layout.base_pos, layout.left_foot_pos, layout.right_foot_pos))

        def horizontal(v: np.ndarray) -> np.ndarray:  # the component along the ground
            return v - height(v)[..., None] * n

        offset = horizontal(base - 0.5 * (lf + rf))
        base_height, velocity = height(base), horizontal(sensors[..., layout.base_linvel])
        # Linear inverted pendulum: a base moving at v over the feet comes to rest v * sqrt(h / g) further on.
        capture = offset + velocity * np.sqrt(np.maximum(base_height, 0.0) / GRAVITY)[..., None]
        return cls(
            q=sensors[..., layout.q], dq=sensors[..., layout.dq], base_height=base_height,
            head_height=height(sensors[..., layout.head_pos]),
            uprightness=-projected_gravity(sensors[..., layout.quat])[..., 2],
            base_linvel=sensors[..., layout.base_linvel], gyro=sensors[..., layout.gyro],
            capture_over_feet=np.linalg.norm(capture, axis=-1),
            feet_height=np.stack([height(lf), height(rf)], -1),
            targets=targets, feet_apart=np.linalg.norm(horizontal(lf - rf), axis=-1))


def smoothstep(x: np.ndarray, lo: float, hi: float) -> np.ndarray:
    u = np.clip((x - lo) / (hi - lo), 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


Pair = tuple[float, float]


@dataclass
class CostWeights:
    """Weight of each named term as (getting up, holding): the standing blend b mixes them per time step,
    w = (1 - b) * getting_up + b * holding. (0, 0) switches a term off."""

    # Each is ~1 lying and 0 standing tall and upright with the base above the feet.
    head_height: Pair = (1.0, 1.0)
    base_height: Pair = (1.0, 1.0)
    # Low while getting up: rising from a squat needs a forward lean (at 1.0, more robots stayed sitting).
    uprightness: Pair = (0.3, 1.0)
    # Feet under the base's capture point: the step out of sitting (with the base alone over the feet and no
    # velocity the sampler sat at u ~ 0.6 for seconds), and a stand that does not drift off its feet (with the
    # base alone, robots that stood still moving at 0.3-0.5 m/s walked off their feet and fell).
    capture_point: Pair = (2.0, 4.0)         # per m
    # A little damping while getting up too: without it robots hopped about half-upright at 5-10 rad/s.
    angular_velocity: Pair = (0.003, 0.02)   # per (rad/s)^2
    base_velocity: Pair = (0.0, 0.5)         # per (m/s)^2
    joint_velocity: Pair = (0.0, 0.001)      # per (rad/s)^2, mean over joints
    feet_grounded: Pair = (0.0, 5.0)         # per m of mean foot height
    default_pose: Pair = (0.0, 2.0)          # per rad^2, mean over joints
    # The joint targets themselves back to the default pose: without it the sampler's noise random-walks the
    # targets of a standing robot wherever the other terms do not care (and it slowly tips over).
    default_targets: Pair = (0.0, 2.0)       # per rad^2, mean over joints
    # 1 - blend: a flat price on not standing. The holding terms above are paid only near standing, so a stand
    # that still moves can cost as much as a deep squat (~0.7 each); this keeps standing the cheaper side.
    not_standing: Pair = (1.0, 1.0)
    # Off by default: metres of feet apart beyond the robot's stance_width_max, as the base rises from the
    # stage-II to the stage-III height (the env's `stance_width` term). Asks whether a get-up without the split
    # the trained policy rises in exists (issue 26): `--planner-set cost.stance_width=20,20`.
    stance_width: Pair = (0.0, 0.0)          # per m
    # The blend ramps from 0 to 1 between these base heights (m) and uprightness values, both smoothsteps.
    # Its top ends at env.standing()'s thresholds (0.28 m, 0.9), so a robot counted as standing is held.
    blend_height: Pair = (0.22, 0.28)
    blend_uprightness: Pair = (0.75, 0.9)
    # Step weights ramp linearly from 1 (first control step) to this (last): a plan is judged more by where it
    # ends than by its first steps, so it may get worse briefly to get out of a kneel or a sit.
    late_weight: float = 3.0

    def validate(self) -> None:
        if not (np.isfinite(self.late_weight) and self.late_weight > 0):
            raise ValueError(f"cost.late_weight must be > 0, got {self.late_weight}")
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "late_weight":
                continue
            if len(v) != 2:
                raise ValueError(f"cost.{f.name} must be a pair, got {v}")
            if f.name.startswith("blend_"):
                if not v[0] < v[1]:
                    raise ValueError(f"cost.{f.name} must be an increasing (low, high) pair, got {v}")
            elif not all(np.isfinite(w) and w >= 0 for w in v):
                raise ValueError(f"cost.{f.name} must be (getting up, holding) weights >= 0, got {v}")


# Term name -> its residual (B, T) of HorizonFeatures, given the robot and the standing blend (B, T).
Term = Callable[[HorizonFeatures, RobotDescription, np.ndarray], np.ndarray]
TERMS: dict[str, Term] = {
    "head_height": lambda f, r, b: np.maximum(r.target_head_height - f.head_height, 0.0) / r.target_head_height,
    "base_height": lambda f, r, b: np.abs(f.base_height - r.target_base_height) / r.target_base_height,
    # Tilt angle / pi, not 1 - cos(tilt): that is flat near upright (25 deg of lean cost 0.09), too weak to
    # get the last bit of the way to env.standing()'s 0.9. Its getting-up weight is low (CostWeights).
    "uprightness": lambda f, r, b: np.arccos(np.clip(f.uprightness, -1.0, 1.0)) / np.pi,
    "capture_point": lambda f, r, b: f.capture_over_feet,
    "angular_velocity": lambda f, r, b: (f.gyro ** 2).sum(-1),
    "base_velocity": lambda f, r, b: (f.base_linvel ** 2).sum(-1),
    "joint_velocity": lambda f, r, b: (f.dq ** 2).mean(-1),
    "feet_grounded": lambda f, r, b: np.maximum(f.feet_height, 0.0).mean(-1),
    "default_pose": lambda f, r, b: ((f.q - r.default_pose) ** 2).mean(-1),
    "default_targets": lambda f, r, b: ((f.targets - r.default_pose) ** 2).mean(-1),
    "not_standing": lambda f, r, b: 1.0 - b,
    "stance_width": lambda f, r, b: rising_split(f.feet_apart, f.base_height, r),
}


class StandingCost:
    """Mean over the horizon of the weighted terms; `terms` gives each weighted term alone (diagnostics)."""

    def __init__(self, robot: RobotDescription, weights: CostWeights | None = None):
        self.robot = robot
        self.weights = weights or CostWeights()
        self.weights.validate()

    def blend(self, base_height: np.ndarray, uprightness: np.ndarray) -> np.ndarray:
        w = self.weights
        return smoothstep(base_height, *w.blend_height) * smoothstep(uprightness, *w.blend_uprightness)

    def terms(self, f: HorizonFeatures) -> dict[str, np.ndarray]:
        """Weighted term -> (B, T)."""
        b = self.blend(f.base_height, f.uprightness)
        out = {}
        for name, fn in TERMS.items():
            up, hold = getattr(self.weights, name)
            if up or hold:
                out[name] = ((1.0 - b) * up + b * hold) * fn(f, self.robot, b)
        return out

    def __call__(self, f: HorizonFeatures) -> np.ndarray:
        """(B,) cost of each candidate: the weighted mean over its horizon."""
        per_step = sum(self.terms(f).values())
        w = np.linspace(1.0, self.weights.late_weight, per_step.shape[-1])
        return per_step @ w / w.sum()
