"""Table III metrics as pure numpy functions of recorded trajectories (paper Section V-B-1).

Every function takes arrays shaped (N trials, T policy steps, ...) plus a `valid` mask (N, T) that is False
for steps after the env ended a trial early, and returns one value per trial (N,). Aggregation over
trials (with a bootstrap spread) is `bootstrap_mean`. Definitions are repeated in docs/evaluation.md.

M_f, S_m and E follow the paper's reading, which is HoST's evaluation (Huang et al., RSS 2025: `EvalLogger` in
legged_gym/scripts/eval/eval_ground.py): M_f per standing step, S_m scaled by 180/pi, E until the robot stands.
The project's earlier readings stay beside them (`feet_movement_cum`, `smoothness_rad2`, `energy_total`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fallrec.training.sim.trials import (
    StandCriteria,
    TrialRecord,
    after,
    first_stand_s,
    first_true,
    stand_then_fall,
    success,
)

M_TO_CM = 100.0
RAD_TO_DEG = 180.0 / math.pi


@dataclass
class Trajectory(TrialRecord):
    """Per-policy-step data of N trials (the newest physics substep of each step): the trial loop's record
    (base height, uprightness, valid, dt) and what the metrics read besides."""

    q: np.ndarray             # (N, T, J) joint positions, rad
    dq: np.ndarray            # (N, T, J) joint velocities, rad/s
    tau: np.ndarray           # (N, T, J) joint torques, Nm
    feet_xy: np.ndarray       # (N, T, 2, 2) [left, right] horizontal foot positions, m
    gate_weights: np.ndarray | None = None  # (N, T, E) MoE gate weights, None without MoE
    base_xy: np.ndarray | None = None       # (N, T, 2) horizontal base position, m (tools/catch_steps)

    @property
    def num_trials(self) -> int:
        return self.q.shape[0]


def until(index: np.ndarray, num_steps: int) -> np.ndarray:
    """(N, T) mask of steps up to and including `index` (all True where index is -1: the whole trial)."""
    return ~after(index, num_steps)


# Why trials fail: with success these partition the trials (each in % of trials), plus the time of the first
# stand (s) and how far the feet travel after it (cm; issue 26: catch steps), NaN for a trial that never stood,
# summarized over the successful trials in reports.
OUTCOMES: dict[str, str] = {
    "never_stood": "never stood (%)",
    "fell_after_standing": "stood, then fell (%)",
    "unstable": "unstable (%)",
    "time_to_stand": "first stand (s)",
    "feet_travel": "feet travel after it (cm)",
}
# The outcomes that are quantities of successful trials, not failure kinds.
STAND_QUANTITIES = ("time_to_stand", "feet_travel")


def trial_outcomes(traj: Trajectory, crit: StandCriteria, window_end: np.ndarray | None = None
                   ) -> dict[str, np.ndarray]:
    """Per trial: which way it failed (never stood / stood then fell / unstable, 100 or 0) and when it first
    stood. Together with `success` the three failure kinds sum to 100 % for every trial."""
    t_stand, fell, ran_to_end = stand_then_fall(traj, crit, window_end)
    stood = t_stand >= 0
    return {
        "never_stood": 100.0 * (~stood & ran_to_end),
        "fell_after_standing": 100.0 * (stood & fell & ran_to_end),
        "unstable": 100.0 * ~ran_to_end,
        "time_to_stand": first_stand_s(t_stand, traj.dt),
        "feet_travel": feet_travel_cm(traj.feet_xy, t_stand, traj.valid),
    }


def feet_travel_cm(feet_xy: np.ndarray, start: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Horizontal path length (cm) of both feet after the first stand `start`, summed over the feet:
    sum_{t>start} sum_f ||p_f,t - p_f,t-1||. 0 for a robot that stands still; a catch step of 3 cm adds 3.
    NaN where start is -1 (never stood)."""
    step = np.linalg.norm(np.diff(feet_xy, axis=1), axis=-1) * M_TO_CM   # (N, T-1, 2)
    keep = after(start, feet_xy.shape[1])[:, 1:] & valid[:, 1:] & valid[:, :-1]
    out = (step.sum(-1) * keep).sum(1)
    return np.where(start >= 0, out, np.nan)


def feet_movement_cum_cm2(feet_xy: np.ndarray, start: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """M_f cum. (cm^2): sum over steps after `start` of the squared horizontal displacement of each foot, summed
    over both feet: sum_{t>start} sum_f ||p_f,t - p_f,t-1||^2. NaN where start is -1 (never stood)."""
    step = np.diff(feet_xy, axis=1) * M_TO_CM                # (N, T-1, 2, 2): p_t - p_{t-1}, t = 1..T-1
    sq = (step**2).sum(axis=(2, 3))                          # (N, T-1)
    keep = after(start, feet_xy.shape[1])[:, 1:] & valid[:, 1:] & valid[:, :-1]
    out = (sq * keep).sum(axis=1)
    return np.where(start >= 0, out, np.nan)


def standing_steps(start: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Valid steps from the first stand `start` on, that step included (HoST's `standingup_times`); 0 if -1."""
    t = np.arange(valid.shape[1])
    return np.where(start >= 0, (valid & (t[None, :] >= start[:, None])).sum(axis=1), 0)


def feet_movement_cm2(feet_xy: np.ndarray, start: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """M_f (cm^2, the paper's reading): `feet_movement_cum_cm2` divided by the number of standing steps, i.e.
    the squared horizontal foot displacement per step after the first stand. NaN where start is -1."""
    return feet_movement_cum_cm2(feet_xy, start, valid) / np.maximum(standing_steps(start, valid), 1)


def smoothness(q: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """S_m (rad^2): sum of squared second differences of joint positions (rad, the state's units), summed over
    joints, divided by the number of executed actions (valid steps): sum_t,j (q_t+1 - 2 q_t + q_t-1)^2 / T."""
    d2 = q[:, 2:] - 2.0 * q[:, 1:-1] + q[:, :-2]             # (N, T-2, J)
    keep = valid[:, 2:] & valid[:, 1:-1] & valid[:, :-2]
    total = ((d2**2).sum(axis=2) * keep).sum(axis=1)
    return total / np.maximum(valid.sum(axis=1), 1)


def smoothness_deg(q: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """S_m ("deg", the paper's reading): `smoothness` times 180/pi, once, as HoST's evaluation prints it."""
    return smoothness(q, valid) * RAD_TO_DEG


def energy_j(dq: np.ndarray, tau: np.ndarray, valid: np.ndarray, dt: float) -> np.ndarray:
    """E (J) over the steps of `valid`: sum over steps and joints of |dq * tau| * dt (mechanical power sampled
    once per policy step). The whole trial gives E total; `valid & until(first stand)` gives the paper's E."""
    power = np.abs(dq * tau).sum(axis=2)
    return (power * valid).sum(axis=1) * dt


def _mean_usage(usage: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Mean over valid steps and joints of usage (N, T, J) clipped to [0, 1]."""
    per_step = np.clip(usage, 0.0, 1.0).mean(axis=2)
    return (per_step * valid).sum(axis=1) / np.maximum(valid.sum(axis=1), 1)


def torque_safety(tau: np.ndarray, torque_limit: np.ndarray | float, valid: np.ndarray) -> np.ndarray:
    """S_tau = 1 - mean_t,j clip(|tau_t,j| / tau_limit_j, 0, 1). 1 = no torque, 0 = always at the limit."""
    return 1.0 - _mean_usage(np.abs(tau) / np.asarray(torque_limit), valid)


def joint_range_safety(q: np.ndarray, joint_range: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """S_theta = 1 - mean_t,j clip(|q_t,j - c_j| / r_j, 0, 1), c_j and r_j the centre and half-width of
    joint j's position range. 1 = every joint at the middle of its range, 0 = always at a limit."""
    lo, hi = joint_range[:, 0], joint_range[:, 1]
    centre, half = (hi + lo) / 2.0, (hi - lo) / 2.0
    return 1.0 - _mean_usage(np.abs(q - centre) / half, valid)


def expert_weight_variance(gate_weights: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """V_e: sum over experts of the variance over the trial's valid steps of that expert's gate weight,
    sum_i Var_t(w_t,i). 0 = the gate never changes; at most 1 - 1/E for hard switching."""
    w = valid[..., None].astype(float)
    n = np.maximum(w.sum(axis=1), 1)                          # (N, 1)
    mean = (gate_weights * w).sum(axis=1) / n                 # (N, E)
    var = (((gate_weights - mean[:, None, :]) ** 2) * w).sum(axis=1) / n
    return var.sum(axis=1)


@dataclass(frozen=True)
class Estimate:
    """Mean over trials with its bootstrap standard error (the ± spread) and a 95 % percentile interval."""

    mean: float
    spread: float
    ci_low: float
    ci_high: float
    n: int

    def as_dict(self) -> dict:
        # JSON has no NaN: a metric with no trials to average is null.
        return {k: None if isinstance(v, float) and not np.isfinite(v) else v for k, v in vars(self).items()}


def bootstrap_mean(values: np.ndarray, rng: np.random.Generator, n_resamples: int = 1000) -> Estimate:
    """Mean of the finite entries of `values`, spread = std of the mean over `n_resamples` resamples (with
    replacement) of the trials. NaNs (trials a metric does not apply to) are left out."""
    x = np.asarray(values, dtype=np.float64)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return Estimate(float("nan"), float("nan"), float("nan"), float("nan"), 0)
    means = x[rng.integers(0, x.size, size=(n_resamples, x.size))].mean(axis=1)
    lo, hi = np.percentile(means, [2.5, 97.5])
    return Estimate(float(x.mean()), float(means.std()), float(lo), float(hi), int(x.size))


# Table III columns in order: key -> (header, better). `success` is in %, the rest per trial. M_f, S_m and E are
# the paper's (HoST's) reading; the column after each is the project's earlier reading of it.
COLUMNS: dict[str, tuple[str, str]] = {
    "success": ("Success (%)", "up"),
    "feet_movement": ("M_f (cm²)", "down"),
    "feet_movement_cum": ("M_f cum. (cm²)", "down"),
    "smoothness": ("S_m (deg)", "down"),
    "smoothness_rad2": ("S_m (rad²)", "down"),
    "energy": ("E (J)", "down"),
    "energy_total": ("E total (J)", "down"),
    "torque_safety": ("S_τ", "up"),
    "joint_range_safety": ("S_θ", "up"),
    "expert_variance": ("V_e", "down"),
}


def trial_metrics(traj: Trajectory, crit: StandCriteria, torque_limit: np.ndarray | float,
                  joint_range: np.ndarray, window_end: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Every Table III metric per trial, computed over the success window (whole episode without pushes). E stops
    at the first stand (HoST); a trial that never stood is summed over its whole window, as HoST does."""
    n, t = traj.base_height.shape
    end = np.full(n, t) if window_end is None else np.asarray(window_end)
    valid = traj.valid & (np.arange(t)[None, :] < end[:, None])
    t_stand = first_true(crit.standing(traj.base_height, traj.uprightness) & valid)
    out = {
        "success": 100.0 * success(traj, crit, end),
        "feet_movement": feet_movement_cm2(traj.feet_xy, t_stand, valid),
        "feet_movement_cum": feet_movement_cum_cm2(traj.feet_xy, t_stand, valid),
        "smoothness": smoothness_deg(traj.q, valid),
        "smoothness_rad2": smoothness(traj.q, valid),
        "energy": energy_j(traj.dq, traj.tau, valid & until(t_stand, t), traj.dt),
        "energy_total": energy_j(traj.dq, traj.tau, valid, traj.dt),
        "torque_safety": torque_safety(traj.tau, torque_limit, valid),
        "joint_range_safety": joint_range_safety(traj.q, joint_range, valid),
    }
    gates = traj.gate_weights
    out["expert_variance"] = expert_weight_variance(gates, valid) if gates is not None else np.full(n, np.nan)
    return out


def bootstrap_ratio(num: np.ndarray, den: np.ndarray, rng: np.random.Generator,
                    n_resamples: int = 1000) -> Estimate:
    """sum(num) / sum(den) over trials (e.g. pushes recovered / applied), spread by resampling the trials."""
    num, den = np.asarray(num, dtype=np.float64), np.asarray(den, dtype=np.float64)
    if den.sum() <= 0:
        return Estimate(float("nan"), float("nan"), float("nan"), float("nan"), 0)
    idx = rng.integers(0, num.size, size=(n_resamples, num.size))
    num_b, den_b = num[idx].sum(axis=1), den[idx].sum(axis=1)
    ratios = num_b[den_b > 0] / den_b[den_b > 0]  # a resample without any push has no ratio
    lo, hi = np.percentile(ratios, [2.5, 97.5])
    return Estimate(float(num.sum() / den.sum()), float(ratios.std()), float(lo), float(hi), int(den.sum()))


def paired_success(reference: np.ndarray, other: np.ndarray) -> dict:
    """Two controllers on the same trials (success 100 or 0 per trial): how many trials each alone succeeded in,
    the difference in success (other - reference, %) with its standard error over trials, and McNemar's exact
    two-sided p-value. Why: trials are paired, so the discordant ones alone carry the comparison; two
    independent ± of ~0.35 on 4000 trials hide differences the pairing resolves."""
    a, b = np.asarray(reference) > 0, np.asarray(other) > 0
    if a.shape != b.shape:
        raise ValueError(f"paired trials need the same trials, got {a.size} and {b.size}")
    only_ref, only_other = int((a & ~b).sum()), int((b & ~a).sum())
    d = 100.0 * (b.astype(float) - a.astype(float))
    discordant = only_ref + only_other
    # Exact binomial test of only_other ~ Bin(discordant, 1/2), two-sided (sum of both tails, capped at 1).
    k = min(only_ref, only_other)
    tail = sum(math.comb(discordant, i) for i in range(k + 1)) / 2 ** discordant if discordant else 1.0  # exact ints
    return {"trials": int(a.size), "both": int((a & b).sum()), "only_reference": only_ref,
            "only_other": only_other, "difference": float(d.mean()),
            "spread": float(d.std(ddof=1) / math.sqrt(a.size)) if a.size > 1 else None,
            "mcnemar_p": min(1.0, 2.0 * tail)}
