"""Privileged predictive-sampling controller (MuJoCo MPC style) on the true simulator state.

Every replan it rolls out perturbed copies of its current joint-target plan from each robot's exact physics
state and MjModel (randomization, latency queue and user forces included) in one `mujoco.rollout` call, and
keeps the cheapest. It is not deployable (it reads what no sensor measures); it exists as

  * an evaluation baseline: `fallrec-eval --checkpoint planner` (Table III, "predictive-sampling MPC"),
  * a viewer controller ("Planner" in fallrec-viewer),
  * a teacher: `PredictiveSampler.label(ids)` returns its action for env robots in the policy's action
    parameterisation, for DAgger-style distillation.

Imports only fallrec.training.sim (never the other way round). See docs/planner.md.
"""

from .cost import CostWeights, StandingCost
from .sampling import PlannerCfg, PlanStats, PredictiveSampler

__all__ = ["CostWeights", "PlanStats", "PlannerCfg", "PredictiveSampler", "StandingCost"]
