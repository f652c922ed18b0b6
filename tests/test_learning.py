"""The learning ladder of the real env (all `-m slow`): a learner that keeps a standing robot standing, teaches a
falling policy to stand, and gets crouched robots up. Each rung failed before the fall termination and the
unclipped critic (docs/history.md, "The learner: why PPO dropped standing robots"): standing starts went
97 % -> 2 % in 25 iterations.

The task is the real env with the aids and randomization off, so a rung measures the learner, not the curricula.
Success is counted per finished episode: a time-out while standing is a success, a fall after standing ends the
episode as a failure. The unassisted probe slice (fallen starts) is excluded.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from fallrec.training.rl.presets import get_preset
from fallrec.training.rl.trainer import Trainer
from fallrec.training.sim.env import FallRecoveryEnv

pytestmark = pytest.mark.slow


def start_env(start: str):
    """Env factory: every episode starts from `start` ("stand" or "crouch"), no randomization, flat, no aids."""

    def make(cfg, num_envs, seed):
        cfg.resets.arbitrary_fraction = 0.0
        cfg.resets.stand_fraction = 1.0 if start == "stand" else 0.0
        cfg.resets.crouch_fraction = 1.0 if start == "crouch" else 0.0
        cfg.resets.bank_size_per_posture = 64
        cfg.randomization.enabled = False
        cfg.terrain.slope_fraction = 0.0
        cfg.curriculum.assist_force = False
        cfg.curriculum.velocity_curriculum = cfg.curriculum.posture_curriculum = False
        cfg.rewards.adaptive_sigma = False
        cfg.probe_fraction = 0.0
        return FallRecoveryEnv(cfg, num_envs=num_envs, seed=seed)

    return make


def train_and_record(tmp_path, start: str, iterations: int, num_envs: int = 512, **policy) -> list[float]:
    """Train the cpu preset; return, per iteration, the success rate of the episodes that finished in it (the
    trainer's `Episode/success` scalar; NaN where none finished)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    preset = get_preset("cpu")
    preset.policy = dataclasses.replace(preset.policy, **policy)
    preset.save_interval = 10 ** 6
    trainer = Trainer(preset, tmp_path, num_envs, 0, env_factory=start_env(start), export_on_finish=False)
    trainer.learn(iterations, progress=False)
    trainer.close()
    acc = EventAccumulator(str(tmp_path / "tb"))
    acc.Reload()
    rates = np.full(iterations, np.nan)
    for event in acc.Scalars("Episode/success"):
        rates[event.step - 1] = event.value
    return rates.tolist()


def window_rates(per_iteration: list[float], size: int) -> list[float]:
    rates = np.array(per_iteration)
    return [float(np.nanmean(rates[i:i + size])) for i in range(0, len(rates), size)]


def test_standing_starts_stay_standing_for_100_iterations(tmp_path):
    """The collapse this guards against was a slide: 96.5 % -> 2 % between iterations 12 and 25, never back. Now,
    after the first 25 iterations (the untrained policy drops some robots while it adapts: measured 70 % success
    over iterations 10-25), every 15-iteration window stays >= 95 % (measured 98.7-100 %) up to iteration 100."""
    rates = train_and_record(tmp_path, "stand", 100)
    windows = window_rates(rates[25:], 15)
    print("success per 15-iteration window from iteration 25:", [round(w, 3) for w in windows])
    assert min(windows) >= 0.95, windows


def test_a_falling_policy_learns_to_stand(tmp_path):
    """Action noise at std 0.4 everywhere (no quieter noise when upright): the untrained policy drops a quarter of
    the robots within 4 iterations and finishes no episode standing early on; PPO must learn to stand (and shrink
    the noise) from standing starts. Measured before this test existed: success 0 -> 97 % by iteration 62."""
    rates = train_and_record(tmp_path, "stand", 80, init_std=0.4, upright_std_scale=1.0)
    early, late = np.nanmean(rates[5:15]), np.nanmean(rates[-15:])
    print(f"success {early:.3f} -> {late:.3f}")
    assert early < 0.5 and late >= 0.9, (early, late)


def test_crouched_starts_learn_to_stand(tmp_path):
    """Crouched on their feet (the last phase of a get-up): the untrained policy's noise drops most of them
    (4-6 % success early); learning must get more of them up. Two runs of one seed are not bit-identical (their
    progress lines agree for ~10 iterations, then part), so the bar sits below the measured spread, not at it:
    late (last 15 iterations) 28.9, 28.7, 28.1, 30.7 % for seeds 0-3 on the dev machine and 18.6 % for seed 0 in
    one CI run; early 4.4-6.0 %. A learner that does not learn stays near the early rate. Before the learner
    fixes, crouched starts earned negative returns (phi)."""
    rates = train_and_record(tmp_path, "crouch", 80)
    early, late = np.nanmean(rates[:15]), np.nanmean(rates[-15:])
    print(f"success {early:.3f} -> {late:.3f}")
    assert late >= 0.12 and late > early + 0.08, (early, late)
