"""Domain randomization applied live: each slider writes one PhysicalParams field of the live robot."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import viser

from fallrec.training.sim.config import RandomizationCfg


@dataclass(frozen=True)
class Param:
    name: str  # GUI key; PhysicalParams field (com_x/y/z combine into com_offset)
    label: str
    lo: float
    hi: float
    step: float
    nominal: float
    train_range: str  # RandomizationCfg field whose range "Randomize" samples
    to_env: float = 1.0  # GUI unit -> env unit (ms -> substeps)


SUBSTEP_MS = 5.0
PARAMS = (
    Param("base_mass_delta", "Base mass Δ (kg)", -2.0, 3.0, 0.1, 0.0, "base_mass_delta_kg"),
    Param("com_x", "CoM offset x (m)", -0.05, 0.05, 0.005, 0.0, "com_offset_m"),
    Param("com_y", "CoM offset y (m)", -0.05, 0.05, 0.005, 0.0, "com_offset_m"),
    Param("com_z", "CoM offset z (m)", -0.05, 0.05, 0.005, 0.0, "com_offset_m"),
    Param("motor_strength", "Motor strength ×", 0.5, 1.5, 0.05, 1.0, "motor_strength"),
    Param("kp_scale", "Kp ×", 0.5, 1.5, 0.05, 1.0, "kp_scale"),
    Param("kd_scale", "Kd ×", 0.5, 1.5, 0.05, 1.0, "kd_scale"),
    Param("restitution", "Restitution", 0.0, 1.0, 0.05, 0.0, "restitution"),
    Param(
        "action_latency",
        "Action latency (ms)",
        0.0,
        40.0,
        SUBSTEP_MS,
        0.0,
        "action_latency_s",
        1 / SUBSTEP_MS,
    ),
    Param("obs_latency", "Obs. latency (ms)", 0.0, 40.0, SUBSTEP_MS, 0.0, "obs_latency_s", 1 / SUBSTEP_MS),
)


def to_env_params(values: dict[str, float]) -> dict:
    """GUI values -> set_randomization kwargs (CoM components merged, latencies in physics substeps)."""
    out: dict = {}
    for p in PARAMS:
        if p.name.startswith("com_"):
            continue
        v = float(np.clip(values[p.name], p.lo, p.hi)) * p.to_env
        out[p.name] = int(round(v)) if p.name.endswith("latency") else v
    out["com_offset"] = np.clip([values["com_x"], values["com_y"], values["com_z"]], -0.05, 0.05)
    return out


class RandomPanel:
    def __init__(self, app):
        self.app = app
        gui = app.server.gui
        gui.add_markdown("Changes apply to the running robot at once. Ground friction: *World ▸ Terrain*.")
        self.sliders = {
            p.name: gui.add_slider(p.label, min=p.lo, max=p.hi, step=p.step, initial_value=p.nominal) for p in PARAMS
        }
        self.randomize = gui.add_button("Randomize (training ranges)", icon=viser.Icon.DICE_5)
        self.nominal = gui.add_button("Nominal", icon=viser.Icon.RESTORE)
        for s in self.sliders.values():
            s.on_update(lambda _: self.apply())
        self.randomize.on_click(lambda _: self._set(self.sample(np.random.default_rng())))
        self.nominal.on_click(lambda _: self._set({p.name: p.nominal for p in PARAMS}))

    def values(self) -> dict[str, float]:
        return {k: s.value for k, s in self.sliders.items()}

    def apply(self) -> None:
        self.app.sim.submit(self.app.core.set_randomization, **to_env_params(self.values()))

    @staticmethod
    def sample(rng: np.random.Generator) -> dict[str, float]:
        cfg = RandomizationCfg()
        out = {}
        for p in PARAMS:
            r = getattr(cfg, p.train_range)
            if r is None:
                out[p.name] = p.nominal
                continue
            lo, hi = (r[0] * 1e3, r[1] * 1e3) if p.train_range.endswith("latency_s") else r
            out[p.name] = float(np.clip(round(rng.uniform(lo, hi) / p.step) * p.step, p.lo, p.hi))
        return out

    def _set(self, values: dict[str, float]) -> None:
        with self.app.server.atomic():
            for k, v in values.items():
                self.sliders[k].value = v  # each assignment re-applies through on_update
