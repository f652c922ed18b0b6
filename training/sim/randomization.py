"""Domain randomization (Section IV-F) and terrain, written into each robot's own MjModel.

`mujoco.rollout` accepts one MjModel per robot (all of the same size), so randomized inertia, actuation,
contact and the tilted ground of each robot live in its model; stepping stays one C-level call.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import mujoco
import numpy as np

from .config import RandomizationCfg, TerrainCfg
from .rotations import quat_rotate, slope_quat


@dataclass
class PhysicalParams:
    """One row per robot. Nominal values mean 'not randomized'."""

    base_mass_delta: np.ndarray   # kg
    link_mass_scale: np.ndarray
    com_offset: np.ndarray        # (N, 3) m, base CoM
    motor_strength: np.ndarray
    kp_scale: np.ndarray
    kd_scale: np.ndarray
    friction: np.ndarray
    restitution: np.ndarray
    action_latency: np.ndarray    # substeps
    obs_latency: np.ndarray       # substeps
    slope: np.ndarray             # rad
    heading: np.ndarray           # rad, direction the slope rises

    @classmethod
    def nominal(cls, n: int, friction: float) -> PhysicalParams:
        z, o = np.zeros(n), np.ones(n)
        return cls(z.copy(), o.copy(), np.zeros((n, 3)), o.copy(), o.copy(), o.copy(), np.full(n, friction),
                   z.copy(), np.zeros(n, np.int64), np.zeros(n, np.int64), z.copy(), z.copy())

    def privileged(self) -> np.ndarray:
        """(N, 12) critic features of the randomized parameters."""
        return np.column_stack([self.base_mass_delta, self.link_mass_scale, self.com_offset, self.motor_strength,
                                self.kp_scale, self.kd_scale, self.friction, self.restitution,
                                self.action_latency, self.obs_latency]).astype(np.float64)

    def ground_normal(self, ids: np.ndarray | None = None) -> np.ndarray:
        ids = slice(None) if ids is None else ids
        q = slope_quat(self.slope[ids], self.heading[ids])
        return quat_rotate(q, np.broadcast_to([0.0, 0.0, 1.0], q[..., 1:].shape))

    def ground_quat(self, ids: np.ndarray) -> np.ndarray:
        return slope_quat(self.slope[ids], self.heading[ids])


PARAM_NAMES = tuple(f.name for f in fields(PhysicalParams))


def sample_params(params: PhysicalParams, ids: np.ndarray, cfg: RandomizationCfg, terrain: TerrainCfg,
                  rng: np.random.Generator, substep_dt: float, scale: float = 1.0,
                  nominal_friction: float = 1.0) -> None:
    """Draw new randomized values for robots `ids` in place (switched-off entries stay nominal; friction stays
    as it is). `scale` in [0, 1] shrinks every range towards its nominal value and the slope range towards its
    low end (the training schedule's ramp); 1 is the configured, paper-wide range."""
    n = len(ids)

    def draw(rng_range, default, shape=(), center=None):
        if not cfg.enabled or rng_range is None:
            return np.broadcast_to(np.asarray(default, dtype=np.float64), (n, *shape)).copy()
        center = default if center is None else center
        lo, hi = (center + scale * (bound - center) for bound in rng_range)
        return rng.uniform(lo, hi, (n, *shape))

    params.base_mass_delta[ids] = draw(cfg.base_mass_delta_kg, 0.0)
    params.link_mass_scale[ids] = draw(cfg.link_mass_scale, 1.0)
    params.com_offset[ids] = draw(cfg.com_offset_m, 0.0, (3,))
    params.motor_strength[ids] = draw(cfg.motor_strength, 1.0)
    params.kp_scale[ids] = draw(cfg.kp_scale, 1.0)
    params.kd_scale[ids] = draw(cfg.kd_scale, 1.0)
    params.friction[ids] = draw(cfg.friction, params.friction[ids], center=nominal_friction)
    params.restitution[ids] = draw(cfg.restitution, 0.0)
    params.action_latency[ids] = np.rint(draw(cfg.action_latency_s, 0.0) / substep_dt).astype(np.int64)
    params.obs_latency[ids] = np.rint(draw(cfg.obs_latency_s, 0.0) / substep_dt).astype(np.int64)
    on_slope = rng.random(n) < terrain.slope_fraction
    slope_lo, slope_hi = terrain.slope_deg
    slope_deg = rng.uniform(slope_lo, slope_lo + scale * (slope_hi - slope_lo), n)
    params.slope[ids] = np.where(on_slope, np.deg2rad(slope_deg), 0.0)
    params.heading[ids] = rng.uniform(-np.pi, np.pi, n)


# Soft-contact time constant used with randomized restitution, and the smallest damping ratio that stays
# stable at 200 Hz (measured over 256 robots x 50 steps: 0.02 -> 102 unstable, 0.2 -> 3, 0.35 -> 0). The
# bounce is therefore capped at e = 0.37 however high the sampled restitution.
CONTACT_TIMECONST = 0.02
MIN_DAMPRATIO = 0.3


def restitution_dampratio(e: np.ndarray) -> np.ndarray:
    """Contact damping ratio whose bounce has restitution e (damped oscillator: e = exp(-pi z / sqrt(1-z^2)));
    e = 0 is critical damping. Bounded below so e -> 1 stays numerically stable."""
    e = np.clip(e, 1e-6, 0.95)
    log_e = np.log(e)
    return np.maximum(-log_e / np.sqrt(np.pi ** 2 + log_e ** 2), MIN_DAMPRATIO)


class ModelWriter:
    """Writes PhysicalParams into per-robot model copies, starting from the nominal model every time."""

    def __init__(self, nominal: mujoco.MjModel, base_body: str):
        self.nominal = nominal
        self.base = nominal.body(base_body).id
        self.floor = nominal.geom("floor").id
        self.robot_bodies = np.arange(1, nominal.nbody)
        self.links = self.robot_bodies[self.robot_bodies != self.base]

    def write(self, model: mujoco.MjModel, p: PhysicalParams, i: int) -> None:
        nom = self.nominal
        mass = nom.body_mass.copy()
        mass[self.links] *= p.link_mass_scale[i]
        mass[self.base] = max(nom.body_mass[self.base] + p.base_mass_delta[i], 0.2 * nom.body_mass[self.base])
        model.body_mass[:] = mass
        ratio = np.divide(mass, nom.body_mass, out=np.ones_like(mass), where=nom.body_mass > 0)
        model.body_inertia[:] = nom.body_inertia * ratio[:, None]  # same shape, scaled density
        model.body_ipos[:] = nom.body_ipos
        model.body_ipos[self.base] += p.com_offset[i]
        s = p.motor_strength[i]
        model.actuator_gainprm[:, 0] = nom.actuator_gainprm[:, 0] * p.kp_scale[i] * s
        model.actuator_biasprm[:, 1] = nom.actuator_biasprm[:, 1] * p.kp_scale[i] * s
        model.actuator_biasprm[:, 2] = nom.actuator_biasprm[:, 2] * p.kd_scale[i] * s
        model.actuator_forcerange[:] = nom.actuator_forcerange * s
        model.geom_friction[:, 0] = p.friction[i]
        if p.restitution[i] > 0:
            model.geom_solref[:] = (CONTACT_TIMECONST, restitution_dampratio(np.array([p.restitution[i]]))[0])
        else:
            model.geom_solref[:] = nom.geom_solref
        model.geom_quat[self.floor] = p.ground_quat(np.array([i]))[0]
