"""Named views into rollout's sensordata, and the per-step state snapshot reward terms read.

All state the env needs comes back from `mujoco.rollout` as sensordata (see the <sensor> block of the MJCF),
so nothing here calls MuJoCo per robot.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np


class SensorLayout:
    """Slices of the sensordata vector, looked up by sensor name in the MJCF."""

    def __init__(self, model: mujoco.MjModel, joint_names: tuple[str, ...]):
        def span(name: str) -> slice:
            s = model.sensor(name)
            return slice(int(s.adr[0]), int(s.adr[0] + s.dim[0]))

        def joint_block(prefix: str) -> slice:
            spans = [span(prefix + j) for j in joint_names]
            start, stop = spans[0].start, spans[-1].stop
            if stop - start != len(joint_names):  # contiguous, in actuator order
                raise ValueError(f"sensors {prefix}* must be contiguous and in actuator order")
            return slice(start, stop)

        self.q = joint_block("q_")
        self.dq = joint_block("dq_")
        self.tau = joint_block("tau_")
        self.gyro = span("imu_gyro")
        self.quat = span("imu_quat")
        self.base_pos = span("base_pos")
        self.base_linvel = span("base_linvel")
        self.head_pos = span("head_pos")
        self.left_foot_pos = span("left_foot_pos")
        self.right_foot_pos = span("right_foot_pos")
        self.left_foot_zaxis = span("left_foot_zaxis")
        self.right_foot_zaxis = span("right_foot_zaxis")
        self.contacts = slice(span("left_foot_touch").start, span("torso_touch").stop)
        self.size = model.nsensordata
        # Observations read only these; the latency ring buffers just this leading block of sensordata.
        self.proprio_end = max(s.stop for s in (self.q, self.dq, self.gyro, self.quat))


def proprio_frame(sensors: np.ndarray, layout: SensorLayout, default_pose: np.ndarray,
                  actions: np.ndarray) -> np.ndarray:
    """(N, PROPRIO_DIM) one step of the policy's observation: joint positions about the default pose, joint
    velocities, the last actions, the gyro and projected gravity (mirror.proprio_mirror maps it)."""
    return np.concatenate([sensors[:, layout.q] - default_pose, sensors[:, layout.dq], actions,
                           sensors[:, layout.gyro], projected_gravity(sensors[:, layout.quat])], axis=1)


def projected_gravity(quat_wxyz: np.ndarray) -> np.ndarray:
    """World gravity direction (0, 0, -1) expressed in the body frame, for (N, 4) unit quaternions."""
    w, x, y, z = quat_wxyz[..., 0], quat_wxyz[..., 1], quat_wxyz[..., 2], quat_wxyz[..., 3]
    # Third row of the rotation matrix R (body->world), negated: R^T @ (0, 0, -1).
    return -np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=-1)


@dataclass
class Snapshot:
    """True (undelayed) state of every robot after the newest physics substep; arrays are (N, ...)."""

    q: np.ndarray
    dq: np.ndarray
    tau: np.ndarray
    gyro: np.ndarray
    base_quat: np.ndarray
    proj_gravity: np.ndarray
    base_pos: np.ndarray
    base_linvel: np.ndarray
    base_height: np.ndarray       # distance above the robot's own (possibly tilted) ground plane
    head_height: np.ndarray
    head_pos: np.ndarray
    left_foot_pos: np.ndarray
    right_foot_pos: np.ndarray
    left_foot_height: np.ndarray
    right_foot_height: np.ndarray
    left_foot_up: np.ndarray      # world z of the foot's z axis (= -g_foot^z of Table I)
    right_foot_up: np.ndarray
    contacts: np.ndarray          # (N, 3) bool: left foot, right foot, torso touching something

    @property
    def uprightness(self) -> np.ndarray:
        """-g_z: 1 upright, 0 lying, -1 upside down."""
        return -self.proj_gravity[:, 2]

    @classmethod
    def from_sensors(cls, sensors: np.ndarray, layout: SensorLayout, ground_normal: np.ndarray) -> Snapshot:
        quat = sensors[:, layout.quat]
        lf, rf = sensors[:, layout.left_foot_pos], sensors[:, layout.right_foot_pos]
        base = sensors[:, layout.base_pos]

        def height(p: np.ndarray) -> np.ndarray:  # ground planes pass through the origin
            return np.einsum("ij,ij->i", p, ground_normal)

        return cls(
            q=sensors[:, layout.q], dq=sensors[:, layout.dq], tau=sensors[:, layout.tau],
            gyro=sensors[:, layout.gyro], base_quat=quat, proj_gravity=projected_gravity(quat),
            base_pos=base, base_linvel=sensors[:, layout.base_linvel], base_height=height(base),
            head_height=height(sensors[:, layout.head_pos]), head_pos=sensors[:, layout.head_pos],
            left_foot_pos=lf, right_foot_pos=rf,
            left_foot_height=height(lf), right_foot_height=height(rf),
            left_foot_up=sensors[:, layout.left_foot_zaxis][:, 2],
            right_foot_up=sensors[:, layout.right_foot_zaxis][:, 2],
            contacts=sensors[:, layout.contacts] > 1e-6,
        )
