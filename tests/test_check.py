"""The trainer's check (rl/check.py): outcome accounting, identical trials at every check, recipe end rules on it,
and a recipe run that ends a phase on a plateau of checks and resumes with its checks."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from rich.console import Console
from test_recipe import crash_at_step, probe_env, small_recipe
from test_train import tb_scalars

from fallrec.training.rl import check as check_mod
from fallrec.training.rl.check import Check, CheckCfg
from fallrec.training.rl.policy_io import read_checkpoint
from fallrec.training.rl.recipe import EndCondition, Phase, PhaseProgress, RecipeError, describe_end, recipe_from_dict
from fallrec.training.rl.trainer import run_recipe
from fallrec.training.sim.trials import TrialRecord

# A real trial env, kept small: 8 poses per posture in the bank, no randomization.
SMALL_ENV = {"resets.bank_size_per_posture": 8, "randomization.enabled": False}
METADATA = {"robot": "biped10", "action_scale": 0.5, "action_mode": "default_offset", "action_clip": 100.0}


def zero_policy(obs: torch.Tensor):
    """Joint targets at the default pose: a fallen robot stays down."""
    return (torch.zeros(obs.shape[0], 10),)


def test_a_check_counts_each_outcome_by_the_one_success_rule(monkeypatch):
    crit_height, dt = 0.30, 0.02
    # four trials (supine, prone, left, right), five steps: never stands / stands and stays / stands then falls /
    # stands, then unstable
    h = np.array([[0.10, 0.10, 0.10, 0.10, 0.10],
                  [0.10, 0.32, 0.33, 0.33, 0.33],
                  [0.10, 0.32, 0.33, 0.10, 0.10],
                  [0.10, 0.32, 0.33, 0.33, 0.33]], np.float32)
    valid = np.ones_like(h, bool)
    valid[3, 3:] = False
    record = TrialRecord(h, np.ones_like(h), valid, dt)
    monkeypatch.setattr(check_mod, "run_trials", lambda env, act, n, steps: record)
    check = Check(CheckCfg(trials=4, seconds=0.1, env=SMALL_ENV), METADATA, nthread=1)
    try:
        assert check._env().criteria.stand_base_height <= crit_height
        result = check.run(zero_policy, iteration=7)
    finally:
        check.close()
    assert (result.iteration, result.success, result.never_stood, result.fell_after_standing,
            result.unstable) == (7, 0.25, 0.25, 0.25, 0.25)
    assert result.by_posture == {"supine": 0.0, "prone": 1.0, "left": 0.0, "right": 0.0}
    assert "25.0 % of 4 trials" in result.line(4) and "; supine 0 / prone 100 / left 0 / right 0 %)" in result.line(4)


def test_every_check_meets_the_same_trials():
    check = Check(CheckCfg(trials=4, seconds=0.1, env=SMALL_ENV | {"randomization.enabled": True}), METADATA, 1)
    starts = []
    try:
        for _ in range(2):
            result = check.run(zero_policy, iteration=0)
            starts.append(check.env.snapshot.base_height.copy())
            assert result.success == 0.0 and result.never_stood == 1.0
            check.env.rng.random(5)  # training-like use of the env between checks changes nothing
    finally:
        check.close()
    np.testing.assert_array_equal(starts[0], starts[1])


@pytest.mark.parametrize("bad, message", [
    ({"check": {"every": 0}}, "every must be a positive integer"),
    ({"check": {"trials": 2}}, "trials must be an integer >= 4"),
    ({"check": {"period": 5}}, "takes env, every, seconds, seed, trials"),
    ({"check": {"env": {"terrain.nope": 1}}}, "no field 'terrain.nope'"),
    ({"end_when": {"check_success": 0.5}}, "needs the recipe's `check"),
    ({"check": {}, "end_when": {"check_success": 0.5, "unassisted_success": 0.5}}, "end_when takes one of"),
    ({"check": {}, "end_when": {"check_plateau": 0}}, "check_plateau must be a positive integer"),
    ({"check": {}, "end_when": {"check_success": 1.5}}, "0 < check_success <= 1"),
    ({"check": {}, "end_when": {"check_plateau": 2, "plateau_min": 1.5}}, "plateau_min is a success in"),
    ({"check": {}, "end_when": {"check_success": 0.5, "plateau_min": 0.3}}, "plateau_min is a success in"),
])
def test_bad_checks_and_check_rules_are_refused(bad, message):
    phase = {"name": "a", "iterations": 3, **({"end_when": bad["end_when"]} if "end_when" in bad else {})}
    data = {"phases": [phase], **({"check": bad["check"]} if "check" in bad else {})}
    with pytest.raises(RecipeError, match=message):
        recipe_from_dict(data, "bad")


def test_a_phase_ends_at_a_check_above_its_level_or_on_a_plateau_of_checks():
    level = Phase("p", iterations=100, end_when=EndCondition(check_success=0.8, min_iterations=20))
    progress = PhaseProgress("r", 0, "p", start_iteration=0)
    checks = {10: 0.85, 20: 0.7, 30: 0.81}  # 10: before min_iterations
    ended = [it for it in range(1, 40) if progress.advance(level, it, 0.0, checks.get(it))]
    assert ended[0] == 30 and progress.checks == [[10, 0.85], [20, 0.7], [30, 0.81]]

    plateau = Phase("p", iterations=200, end_when=EndCondition(check_plateau=2, min_gain=0.02, min_iterations=15))
    progress = PhaseProgress("r", 0, "p", start_iteration=0)
    # 10 is before min_iterations. Windows of 2 over 20..: (20, 30) vs nothing yet; at 50: mean(40, 50) 0.60 vs
    # mean(20, 30) 0.50, +0.10; at 60: mean(50, 60) 0.605 vs mean(30, 40) 0.55, +0.055; at 70: mean(60, 70) 0.61
    # vs mean(40, 50) 0.60, +0.01 < 0.02 -> ends at 70, although check 70 is the best single one
    checks = {10: 0.90, 20: 0.45, 30: 0.55, 40: 0.55, 50: 0.65, 60: 0.56, 70: 0.66}
    ended = [it for it in range(1, 90) if progress.advance(plateau, it, None, checks.get(it))]
    assert ended[0] == 70 and progress.window_gain(plateau.end_when) == pytest.approx(0.01)
    assert PhaseProgress.from_state({**progress.state_dict(), "stale": 3}).checks == progress.checks  # old field


def test_a_plateau_below_its_floor_does_not_end_the_phase():
    """A run that has not learned the task is flat too (checks at 0 %): with plateau_min the plateau counts only
    once the last window reaches it, so the phase runs on (here to its cap) until it does."""
    floor = EndCondition(check_plateau=2, plateau_min=0.3)
    phase = Phase("learn", iterations=120, end_when=floor)
    progress = PhaseProgress("r", 0, "learn", start_iteration=0)
    checks = {10: 0.0, 20: 0.0, 30: 0.0, 40: 0.0, 50: 0.0, 60: 0.0}
    assert [it for it in range(1, 121) if progress.advance(phase, it, None, checks.get(it))][0] == 120
    assert progress.window_gain(floor) == 0.0 and progress.window_mean(floor) == 0.0
    no_floor = Phase("learn", iterations=120, end_when=EndCondition(check_plateau=2))
    progress = PhaseProgress("r", 0, "learn", start_iteration=0)
    assert [it for it in range(1, 121) if progress.advance(no_floor, it, None, checks.get(it))][0] == 40
    # Flat above the floor ends it: at 80 the last two average 0.35 and gained nothing over the two before.
    checks = {10: 0.0, 20: 0.1, 30: 0.2, 40: 0.3, 50: 0.35, 60: 0.35, 70: 0.35, 80: 0.35}
    progress = PhaseProgress("r", 0, "learn", start_iteration=0)
    assert [it for it in range(1, 121) if progress.advance(phase, it, None, checks.get(it))][0] == 80
    assert progress.over(phase, 80) and "at 30% or more" in describe_end(floor)


def test_a_recipe_phase_ends_on_a_plateau_of_checks_and_resumes_with_them(tmp_path):
    """The fake task's tiny policy never gets a real robot up: every check is 0 %, so the plateau rule (windows of
    2 checks, no gain) ends phase 1 at its fourth check, also across a kill between checks."""
    data = small_recipe({"name": "first", "num_envs": 8, "iterations": 30, "end_when": {"check_plateau": 2}},
                        {"name": "second", "num_envs": 8, "iterations": 1})
    data["check"] = {"every": 2, "trials": 4, "seconds": 0.1, "env": dict(SMALL_ENV)}
    recipe = recipe_from_dict(data, "small")
    with pytest.raises(RuntimeError, match="power cut"):
        run_recipe(recipe, tmp_path, env_factory=crash_at_step(8 * 5 + 3),  # inside iteration 6
                   console=Console(record=True), progress=False)
    saved = read_checkpoint(tmp_path / "checkpoints" / "latest.pt", "fallrec-train")["recipe_phase"]
    assert saved["checks"] == [[2, 0.0], [4, 0.0]] and not saved["done"]
    console = Console(record=True, width=400)
    run_recipe(recipe, tmp_path, resume=True, env_factory=probe_env, console=console, progress=False)
    text = console.export_text()
    assert "check at it 8: 0.0 % of 4 trials" in text and "check at it 10" not in text
    assert " h of training compute |" in text and "since iteration" not in text  # counted from 0, across the kill
    assert "phase first: plateau rule from 4 checks" in text
    assert "phase first: last 2 checks +0.0 points over the 2 before (ends below +1)" in text
    lines = [x for x in text.splitlines() if x.startswith("it ")]
    assert [int(x.split()[1]) for x in lines] == [5, 6, 7, 8, 9]  # phase 1 ends at 8, phase 2 runs one
    scalars = tb_scalars(tmp_path)
    assert [s for s, _ in scalars["Check/success"]] == [2, 4, 6, 8]
    assert [s for s, _ in scalars["Check/success_right"]] == [2, 4, 6, 8]
    assert all(t > 0 for _, t in scalars["Perf/check_time"])


def test_a_check_observes_only_the_run_trains_the_same_without_it(tmp_path):
    """Checks run on their own env and leave the run's random streams alone: the same recipe with and without
    them ends with the same networks."""
    phases = ({"name": "first", "num_envs": 8, "iterations": 4},)
    plain = recipe_from_dict(small_recipe(*phases), "small")
    checked = recipe_from_dict({**small_recipe(*phases), "check": {"every": 2, "trials": 4, "seconds": 0.1,
                                                                    "env": dict(SMALL_ENV)}}, "small")
    states = []
    for recipe, out in ((plain, tmp_path / "plain"), (checked, tmp_path / "checked")):
        run_recipe(recipe, out, env_factory=probe_env, console=Console(record=True), progress=False)
        states.append(read_checkpoint(out / "checkpoints" / "latest.pt", "fallrec-train")["alg"]["actor_state_dict"])
    assert "Check/success" in tb_scalars(tmp_path / "checked") and "Check/success" not in tb_scalars(tmp_path / "plain")
    for name, tensor in states[0].items():
        torch.testing.assert_close(states[1][name], tensor, rtol=0, atol=0, msg=name)


def test_a_preset_runs_check_is_kept_in_its_config_and_resumed_with_it(tmp_path):
    """--check-every turns the check on; --check-trials alone is refused (it sized nothing before); the check a
    preset run was started with is written to config.json and comes back on --resume, where a flag may change it."""
    from fake_env import fake_env_factory
    from test_train import tiny_preset

    from fallrec.training.rl.train import build_parser, preset_check
    from fallrec.training.rl.trainer import Trainer

    def args(*flags):
        return build_parser().parse_args(["--out", str(tmp_path), *flags])

    with pytest.raises(ValueError, match="pass --check-every K too"):
        preset_check(args("--check-trials", "64"))
    assert preset_check(args()) is None
    with pytest.raises(ValueError, match="trials must be an integer >= 4"):
        preset_check(args("--check-every", "5", "--check-trials", "2"))
    started = preset_check(args("--check-every", "50", "--check-trials", "32"))
    assert (started.every, started.trials) == (50, 32)
    Trainer(tiny_preset(), tmp_path, 8, 0, env_factory=fake_env_factory, export_on_finish=False,
            check=started).learn(1)
    assert preset_check(args("--resume")) == started
    assert preset_check(args("--resume", "--check-trials", "64")) == CheckCfg(every=50, trials=64)
    assert preset_check(args("--check-every", "7")) == CheckCfg(every=7)  # a new run reads no config
    with pytest.raises(ValueError, match="pass --check-every K too"):
        preset_check(args("--check-set", "terrain.slope_fraction=1.0"))
    with pytest.raises(ValueError, match="no field 'terrain.nope'"):
        preset_check(args("--resume", "--check-set", "terrain.nope=1"))
    sloped = preset_check(args("--resume", "--check-set", "terrain.slope_fraction=1.0",
                               "--check-set", "terrain.slope_deg=(15.0, 15.0)"))
    assert sloped.every == 50 and sloped.env == {"terrain.slope_fraction": 1.0, "terrain.slope_deg": (15.0, 15.0)}
    Trainer(tiny_preset(), tmp_path, 8, 0, resume=True, env_factory=fake_env_factory, export_on_finish=False,
            check=sloped).learn(2)
    again = preset_check(args("--resume"))  # through config.json: a tuple comes back as a list
    assert again.env["terrain.slope_deg"] == [15.0, 15.0] and again.trials == 32
    assert Check(again, METADATA, 1).cfg.env["terrain.slope_fraction"] == 1.0  # and still validates


@pytest.mark.parametrize("flags", [["--check-trials", "64"], ["--check-every", "10"],
                                   ["--check-set", "terrain.slope_fraction=1.0"]])
def test_a_recipe_refuses_the_check_flags(tmp_path, capsys, flags):
    from fallrec.training.rl.train import main

    assert main(["--recipe", "scratch", "--out", str(tmp_path), *flags]) == 2
    assert f"{flags[0]}: a recipe sets every phase's settings" in capsys.readouterr().out
    assert not (tmp_path / "config.json").exists()
