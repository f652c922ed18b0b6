"""Robot description: one TOML file next to the robot's MJCF (assets/robots/<name>.toml).

Everything the learning code knows about a robot comes from here, so another robot is one new MJCF plus
one new description file.
"""

from __future__ import annotations

import functools
import tomllib
from dataclasses import dataclass, fields
from functools import cached_property
from pathlib import Path

import mujoco
import numpy as np

ASSETS_DIR = Path(__file__).resolve().parents[2] / "assets"  # training/sim/robot.py -> repo root
ROBOTS_DIR = ASSETS_DIR / "robots"
# The policy this repository ships (trained with `fallrec-train --preset cpu`): default of the viewer and eval.
SHIPPED_POLICY = ASSETS_DIR / "policy" / "policy.pt"


class RobotDescriptionError(ValueError):
    """The description file and its MJCF disagree, or a field is missing."""


@dataclass(frozen=True)
class RobotDescription:
    name: str
    mjcf_path: Path
    base_body: str
    joint_names: tuple[str, ...]
    left_joints: tuple[str, ...]
    right_joints: tuple[str, ...]
    mirror_sign: np.ndarray
    hip_joints: tuple[str, ...]
    knee_joints: tuple[str, ...]
    ankle_joints: tuple[str, ...]
    default_pose: np.ndarray
    kp: np.ndarray
    kd: np.ndarray
    torque_limit: float
    velocity_limit_safe: float
    velocity_limit_loose: float
    base_velocity_limit_safe: float
    base_velocity_limit_loose: float
    nominal_base_height: float
    target_base_height: float
    target_head_height: float
    stage2_base_height: float
    stage3_base_height: float
    stand_base_height: float
    stand_uprightness: float
    hip_deviation_max: float
    hip_deviation_min: float
    knee_deviation_max: float
    knee_deviation_min: float
    ankle_parallel_var: float
    stance_width_max: float

    @property
    def num_joints(self) -> int:
        return len(self.joint_names)

    def joint_index(self, names: tuple[str, ...]) -> np.ndarray:
        return np.array([self.joint_names.index(n) for n in names], dtype=np.int64)

    @cached_property
    def left_idx(self) -> np.ndarray:
        return self.joint_index(self.left_joints)

    @cached_property
    def right_idx(self) -> np.ndarray:
        return self.joint_index(self.right_joints)

    @cached_property
    def hip_idx(self) -> np.ndarray:
        return self.joint_index(self.hip_joints)

    @cached_property
    def knee_idx(self) -> np.ndarray:
        return self.joint_index(self.knee_joints)

    @cached_property
    def ankle_idx(self) -> np.ndarray:
        return self.joint_index(self.ankle_joints)

    def load_model(self) -> mujoco.MjModel:
        model = mujoco.MjModel.from_xml_path(str(self.mjcf_path))
        self._check_against(model)
        return model

    @cached_property
    def joint_range(self) -> np.ndarray:
        """(num_joints, 2) position limits read from the MJCF."""
        model = mujoco.MjModel.from_xml_path(str(self.mjcf_path))
        return np.array([model.joint(n).range for n in self.joint_names])

    def _check_against(self, model: mujoco.MjModel) -> None:
        if model.nu != self.num_joints:
            raise RobotDescriptionError(f"{self.name}: MJCF has {model.nu} actuators, description {self.num_joints}")
        for i, name in enumerate(self.joint_names):
            act = model.actuator(i)
            if model.joint(act.trnid[0]).name != name:
                raise RobotDescriptionError(f"{self.name}: actuator {i} drives {model.joint(act.trnid[0]).name!r}, "
                                            f"description says {name!r}")
            if not np.isclose(act.gainprm[0], self.kp[i]) or not np.isclose(-act.biasprm[2], self.kd[i]):
                raise RobotDescriptionError(f"{self.name}: Kp/Kd of {name!r} differ between MJCF "
                                            f"({act.gainprm[0]}, {-act.biasprm[2]}) and description "
                                            f"({self.kp[i]}, {self.kd[i]})")


@functools.cache
def physics_timestep(name: str = "biped10") -> float:
    """Seconds per mj_step: the robot MJCF's `<option timestep>`, the one place the physics timestep is set."""
    return float(load_robot(name).load_model().opt.timestep)


def load_robot(name: str = "biped10", robots_dir: Path = ROBOTS_DIR) -> RobotDescription:
    path = robots_dir / f"{name}.toml"
    if not path.exists():
        known = sorted(p.stem for p in robots_dir.glob("*.toml"))
        raise RobotDescriptionError(f"unknown robot {name!r}; known robots: {', '.join(known)}")
    raw = tomllib.loads(path.read_text())
    raw["mjcf_path"] = robots_dir / raw.pop("mjcf")
    values = {}
    for f in fields(RobotDescription):
        if f.name not in raw:
            raise RobotDescriptionError(f"{path}: missing field {f.name!r}")
        v = raw[f.name]
        if isinstance(v, list):
            v = np.asarray(v, dtype=np.float64) if isinstance(v[0], float) else tuple(v)
        values[f.name] = v
    return RobotDescription(**values)
