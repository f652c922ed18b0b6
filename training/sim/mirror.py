"""Left-right mirror symmetry of the robot: the sagittal (x-z) plane maps a state, an observation or an action of
the robot onto the mirrored robot's.

The robot (assets/robots/biped10.xml) is its own mirror image, so a policy that gets up from a left-side fall
knows, in principle, the right-side get-up too: the mirror image of every move. `Mirror` is that map on vectors, a
signed permutation `x'[i] = sign[i] * x[index[i]]`:

- joints: a left joint's value goes to its right twin and back, times `RobotDescription.mirror_sign` (yaw and roll
  flip sign; pitch and knee do not): positions, velocities, actions;
- body angular velocity (a pseudo-vector): (-wx, wy, -wz); body-frame vectors such as projected gravity: (x, -y, z);
- a proprioception frame (env._proprio: q - default, dq, action, gyro, gravity) is those blocks in order, a
  history is one frame map per step.

The policy's mirror loss (AlgoCfg.lambda_mirror, rl/ppo.py) uses the history and action maps; `mirror_state` maps a
MuJoCo state (free joint + joints), which is how tests/test_mirror.py shows the maps are right: a mirrored state
driven by mirrored actions produces the mirrored observations, step after step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import PROPRIO_DIM
from .robot import RobotDescription

# Under the mirror y -> -y: a vector keeps x and z and negates y; a pseudo-vector (angular velocity) the opposite.
VECTOR_SIGN = np.array([1.0, -1.0, 1.0])
PSEUDOVECTOR_SIGN = -VECTOR_SIGN


@dataclass(frozen=True)
class Mirror:
    """x'[..., i] = sign[i] * x[..., index[i]] on the last axis: a signed permutation, its own inverse."""

    index: np.ndarray  # (D,) int
    sign: np.ndarray  # (D,) +-1.0

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return x[..., self.index] * self.sign

    @property
    def dim(self) -> int:
        return len(self.index)

    @staticmethod
    def concat(*parts: Mirror) -> Mirror:
        """The map of a vector made of the parts' vectors one after the other."""
        offsets = np.cumsum([0, *(p.dim for p in parts[:-1])])
        return Mirror(np.concatenate([p.index + o for p, o in zip(parts, offsets, strict=True)]),
                      np.concatenate([p.sign for p in parts]))

    def repeat(self, times: int) -> Mirror:
        """The map of `times` such vectors one after the other (e.g. the steps of a history)."""
        return Mirror.concat(*([self] * times))


def _signs(signs: np.ndarray) -> Mirror:
    return Mirror(np.arange(len(signs)), np.asarray(signs, dtype=np.float64))


def joint_mirror(robot: RobotDescription) -> Mirror:
    """Joint-space map in actuator order: each left joint swaps with its right twin, times mirror_sign."""
    index = np.arange(robot.num_joints)
    sign = np.ones(robot.num_joints)
    for left, right, s in zip(robot.left_idx, robot.right_idx, robot.mirror_sign, strict=True):
        index[left], index[right] = right, left
        sign[left] = sign[right] = s
    return Mirror(index, sign)


def proprio_mirror(robot: RobotDescription) -> Mirror:
    """One proprioception frame (PROPRIO_DIM = 3 joint blocks + gyro + projected gravity, env._proprio)."""
    joints = joint_mirror(robot)
    if not np.allclose(joints(robot.default_pose), robot.default_pose):  # frames hold q - default_pose
        raise ValueError(f"{robot.name}: the default pose is not its own mirror image")
    frame = Mirror.concat(joints, joints, joints, _signs(PSEUDOVECTOR_SIGN), _signs(VECTOR_SIGN))
    if frame.dim != PROPRIO_DIM:
        raise ValueError(f"{robot.name}: a mirrored frame has {frame.dim} values, observations {PROPRIO_DIM}")
    return frame


def history_mirror(robot: RobotDescription, history_len: int) -> Mirror:
    """The policy's observation: `history_len` proprioception frames, flattened oldest first."""
    return proprio_mirror(robot).repeat(history_len)


def policy_mirrors(robot: RobotDescription, history_len: int) -> tuple[Mirror, Mirror]:
    """(history map, action map): what the policy's mirror loss needs."""
    return history_mirror(robot, history_len), joint_mirror(robot)


def mirror_quaternion(quat_wxyz: np.ndarray) -> np.ndarray:
    """The orientation of the mirrored body: R' = S R S with S = diag(1, -1, 1), i.e. (w, -x, y, -z)."""
    return quat_wxyz * np.array([1.0, -1.0, 1.0, -1.0])


def mirror_state(robot: RobotDescription, qpos: np.ndarray, qvel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """qpos (7 + J) and qvel (6 + J) of the free-floating robot (free joint first) mirrored in the world's x-z
    plane. MuJoCo's free-joint angular velocity is in the body frame, a pseudo-vector like the gyro."""
    joints = joint_mirror(robot)
    pos = np.concatenate([qpos[..., :3] * VECTOR_SIGN, mirror_quaternion(qpos[..., 3:7]), joints(qpos[..., 7:])],
                         axis=-1)
    vel = np.concatenate([qvel[..., :3] * VECTOR_SIGN, qvel[..., 3:6] * PSEUDOVECTOR_SIGN, joints(qvel[..., 6:])],
                         axis=-1)
    return pos, vel
