"""What defines an evaluation run (`EvalCfg`), the no-network baselines and the user-facing `EvalError`.

Shared by the CLI (evaluate.py) and the trials (rollout.py), so that rollout does not import the CLI.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

# No network: zero torque / PD hold at the default pose / predictive-sampling MPC on the true state.
BASELINES = ("limp", "hold", "planner")
EVAL_POSTURES = ("supine", "prone", "left", "right", "arbitrary")
Range = tuple[float, float]


class EvalError(Exception):
    """Bad input the user can fix; printed as one line, exit code 2."""


@dataclass
class EvalCfg:
    """Everything that defines an evaluation run (recorded in the JSON as `config`)."""

    trials: int = 4000
    postures: tuple[str, ...] = EVAL_POSTURES
    slope_deg: Range | None = None    # None: flat ground
    push_mps: float | None = None     # None: no pushes
    friction: Range | None = None     # None: the randomization config's range (or nominal without it)
    payload_kg: Range | None = None   # added to the base mass; None: as friction
    randomize: bool = True
    episode_s: float | None = None    # None: 10 s, or 20 s with pushes so several pushes fit
    seed: int = 0
    batch_size: int = 1000
    threads: int = 2                  # physics threads (mujoco.rollout)
    policy_threads: int = 1           # torch threads for the policy forward
    push_settle_s: float = 1.0        # standing this long before a push
    push_window_s: float = 4.0        # a push is recovered if the robot stands again this long after it
    bootstrap: int = 1000
    planner: dict[str, Any] = field(default_factory=dict)  # PlannerCfg fields the 'planner' controller changes

    @property
    def episode_seconds(self) -> float:
        if self.episode_s is not None:
            return self.episode_s
        return 20.0 if self.push_mps else 10.0
