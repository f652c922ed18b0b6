"""Recipes (rl/recipe.py): loading and validation, phase ends, phase changes, and resume inside and between phases."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from fake_env import FakeFallEnv
from rich.console import Console
from test_train import tb_scalars

from fallrec.training.rl.policy_io import read_checkpoint
from fallrec.training.rl.recipe import (
    DEFAULT_RECIPE,
    EndCondition,
    Phase,
    PhaseProgress,
    RecipeError,
    check_revision,
    load_recipe,
    recipe_from_dict,
    recipe_names,
)
from fallrec.training.rl.train import _recipe_run, build_parser, main
from fallrec.training.rl.trainer import run_recipe

TESTS_DIR = Path(__file__).resolve().parent
TINY = TESTS_DIR / "recipes" / "tiny.toml"
SMALL = {"policy.expert_hidden": [32, 16, 16], "policy.estimator_hidden": [32, 16], "critic_hidden": [32, 32],
         "algo.num_steps_per_env": 8, "algo.num_mini_batches": 2, "save_interval": 2}


def small_recipe(*phases: dict, name: str = "small") -> dict:
    return {"description": "test", "preset": "cpu", "set": dict(SMALL), "phases": list(phases)}


class ProbeEnv(FakeFallEnv):
    """The fake task, logging Episode/unassisted_success = 1 for every finished episode (a probe that succeeds)."""

    def __init__(self, cfg=None, num_envs=16, seed=0):
        super().__init__(cfg, num_envs, seed, episode_length=4)

    def step(self, actions):
        obs, rew, dones, extras = super().step(actions)
        if dones.any():
            extras["log"]["Episode/unassisted_success"] = torch.ones(int(dones.sum()))
        return obs, rew, dones, extras


def probe_env(cfg, num_envs, seed):
    return ProbeEnv(cfg, num_envs, seed)


def crash_at_step(n: int):
    """An env factory of ProbeEnvs whose n-th env step, counted over every env it builds, raises "power cut"."""
    calls = {"n": 0}

    def factory(cfg, num_envs, seed):
        env = probe_env(cfg, num_envs, seed)
        step = env.step

        def counted(actions):
            calls["n"] += 1
            if calls["n"] == n:
                raise RuntimeError("power cut")
            return step(actions)

        env.step = counted
        return env

    return factory


def progress_lines(console: Console) -> list[str]:
    return [line for line in console.export_text().splitlines() if line.startswith("it ")]


# ------------------------------------------------------------------------------------------- the files


def test_every_shipped_recipe_loads_and_help_lists_them():
    assert {"bc", "scratch"} <= set(recipe_names())
    for name in recipe_names():
        recipe = load_recipe(name)
        assert recipe.phases and all(recipe.phase_envs(i) > 0 for i in range(len(recipe.phases)))
    text = build_parser().format_help()
    assert "recipes (" in text and "bc (default):" in text and "scratch:" in text


def test_scratch_recipe_phases_carry_the_lineage_settings():
    recipe = load_recipe("scratch")
    names = [p.name for p in recipe.phases]
    assert names == ["learn", "polish", "replay", "settle"]
    first, last = recipe.phase_preset(0), recipe.phase_preset(len(names) - 1)
    assert first.algo.l2c2_fraction == 0.25 and not first.algo.overlap_collection
    assert last.algo.schedule == "fixed" and last.policy.std_range == (0.05, 0.4)
    assert last.env_overrides["termination.fall_penalty"] == 10.0 and recipe.phase_envs(len(names) - 1) == 2048
    # replay: 2048 robots, overlapped (as much per sample as 1024 sequential, ~15–20 % less compute: docs/training.md)
    replay = recipe.phase_preset(2)
    assert recipe.phase_envs(2) == 2048 and replay.algo.overlap_collection
    assert replay.env_overrides["stuck_replay.fraction"] == 0.5
    # every phase but the last ends once the check (the mean policy) stops gaining
    assert recipe.check is not None and all(p.end_when.check_plateau for p in recipe.phases[:-1])


@pytest.mark.parametrize("bad, message", [
    ({"phases": []}, "no \\[\\[phases\\]\\]"),
    ({"phases": [{"name": "a"}]}, "iteration cap"),
    ({"phases": [{"name": "a", "iterations": 0}]}, "positive integer"),
    ({"phases": [{"name": "a", "iterations": 3, "stages": ["nope"]}]}, "unknown stage 'nope'"),
    ({"phases": [{"name": "a", "iterations": 3, "set": {"algo.nope": 1}}]}, "no field 'algo.nope'"),
    ({"phases": [{"name": "a", "iterations": 3, "speed": 1}]}, "unknown field"),
    ({"phases": [{"name": "a", "iterations": 3, "end_when": {"unassisted_success": 1.5}}]}, "0 < unassisted"),
    ({"phases": [{"name": "a", "iterations": 3, "end_when": {"success": 0.5}}]}, "end_when takes"),
    ({"phases": [{"name": "a", "iterations": 3}, {"name": "a", "iterations": 3}]}, "names must differ"),
    ({"phases": [{"name": "a", "iterations": 3},
                 {"name": "b", "iterations": 3, "set": {"policy.num_experts": 4}}]}, "networks differ"),
    ({"preset": "nope", "phases": [{"name": "a", "iterations": 3}]}, "unknown preset"),
    ({"warm_start": {"robots": 8}, "phases": [{"name": "a", "iterations": 3}]}, "takes robots and seconds"),
    ({"warm_start": {"robots": 0, "seconds": 2.0}, "phases": [{"name": "a", "iterations": 3}]}, "robots >= 1"),
])
def test_bad_recipes_are_refused_before_training(bad, message):
    with pytest.raises(RecipeError, match=message):
        recipe_from_dict(bad, "bad")


def test_the_default_recipe_is_the_scratch_one_with_a_warm_start(tmp_path):
    assert DEFAULT_RECIPE == "bc"
    scratch, bc = load_recipe("scratch"), load_recipe("bc")
    assert bc.phases == scratch.phases and bc.preset == scratch.preset
    assert bc.set == {**scratch.set, "algo.actor_warmup_iterations": 50, "algo.actor_normalizer_until": 0}
    assert bc.phase_preset(0).algo.actor_warmup_iterations == 50
    assert scratch.warm_start is None and bc.warm_start.robots == 192 and bc.warm_start.seconds == 6.0
    assert bc.description != scratch.description
    assert recipe_from_dict(json.loads(json.dumps(bc.to_dict())), "bc") == bc  # as config.json stores it
    loop = tmp_path / "loop.toml"
    loop.write_text('extends = "nope"\n')
    with pytest.raises(RecipeError, match="extends unknown recipe 'nope'"):
        load_recipe(str(loop))


def test_unknown_recipe_and_bad_toml_name_the_problem(tmp_path):
    with pytest.raises(RecipeError, match="unknown recipe 'nope'; recipes: .*scratch"):
        load_recipe("nope")
    broken = tmp_path / "broken.toml"
    broken.write_text("phases = [")
    with pytest.raises(RecipeError, match="not valid TOML"):
        load_recipe(str(broken))


def test_recipe_and_preset_flags_do_not_mix(tmp_path, capsys):
    assert main(["--recipe", str(TINY), "--iterations", "3", "--out", str(tmp_path / "r")]) == 2
    assert "--iterations: a recipe sets" in capsys.readouterr().out
    assert main(["--recipe", "nope", "--out", str(tmp_path / "r")]) == 2
    assert "unknown recipe" in capsys.readouterr().out


def test_preset_with_recipe_runs_the_recipe_on_that_base_and_a_resume_keeps_it(tmp_path):
    """`--recipe R --preset P`: R's phases on base P (Table III's rows), named for it and kept in config.json."""
    parse = build_parser().parse_args
    recipe = _recipe_run(parse(["--recipe", str(TINY), "--preset", "no-cnn", "--out", str(tmp_path)]))
    assert recipe.preset == "no-cnn" and recipe.rebased and recipe.phase_preset(0).name == "tiny:first@no-cnn"
    assert not recipe.phase_preset(0).policy.use_cnn and load_recipe(str(TINY)).phase_preset(0).name == "tiny:first"
    run_recipe(recipe.with_base(max_samples=64), tmp_path, env_factory=probe_env, console=Console(quiet=True),
               progress=False)
    saved = _recipe_run(parse(["--resume", "--out", str(tmp_path)]))
    assert (saved.preset, saved.rebased, saved.max_samples) == ("no-cnn", True, 64)
    with pytest.raises(ValueError, match="on preset 'no-cnn', not 'mlp'"):
        _recipe_run(parse(["--resume", "--preset", "mlp", "--out", str(tmp_path)]))
    with pytest.raises(RecipeError, match="unknown preset"):
        _recipe_run(parse(["--recipe", str(TINY), "--preset", "bogus", "--out", str(tmp_path / "b")]))


# ------------------------------------------------------------------------------------------- phase ends


def test_a_phase_ends_at_its_cap_or_once_its_condition_held():
    phase = Phase("p", iterations=10, end_when=EndCondition(0.5, hold_iterations=3, min_iterations=2))
    progress = PhaseProgress("r", 0, "p", start_iteration=100)
    # iteration 101: before min_iterations; 102-103 held; 104 dips; 105-107 hold three times -> done at 107
    rates = {101: 0.9, 102: 0.6, 103: 0.7, 104: 0.4, 105: 0.5, 106: 0.8, 107: 0.9}
    ended = [it for it, rate in rates.items() if progress.advance(phase, it, rate)]
    assert ended == [107] and progress.held == 3
    capped = PhaseProgress("r", 0, "p", start_iteration=0)
    assert [it for it in range(1, 12) if capped.advance(phase, it, None)][0] == 10


# ------------------------------------------------------------------------------------------- runs


def test_phases_run_in_order_in_one_run_directory(tmp_path):
    recipe = recipe_from_dict(small_recipe(
        {"name": "first", "num_envs": 8, "iterations": 3},
        {"name": "second", "num_envs": 16, "iterations": 4, "stages": ["polish"]}), "small")
    console = Console(record=True, width=400)
    run_recipe(recipe, tmp_path, env_factory=probe_env, console=console, progress=False)
    lines = progress_lines(console)
    assert [int(x.split()[1]) for x in lines] == list(range(1, 8))  # iterations count across phases
    assert all("phase 1/2 first" in x for x in lines[:3]) and all("phase 2/2 second" in x for x in lines[3:])
    config = json.loads((tmp_path / "config.json").read_text())
    assert config["recipe"]["name"] == "small" and config["phase"] == {"index": 1, "name": "second",
                                                                       "start_iteration": 3}
    assert config["run"]["num_envs"] == 16 and config["run"]["preset"]["name"] == "small:second"
    latest = read_checkpoint(tmp_path / "checkpoints" / "latest.pt", "fallrec-train")
    assert latest["iteration"] == 7 and latest["recipe_phase"]["index"] == 1 and latest["recipe_phase"]["done"]
    assert [v for _, v in tb_scalars(tmp_path)["Recipe/phase"]] == [0, 0, 0, 1, 1, 1, 1]
    assert (tmp_path / "policy.pt").is_file() and (tmp_path / "policy.onnx").is_file()


def test_a_phase_ends_early_when_the_probe_holds_its_level(tmp_path):
    recipe = recipe_from_dict(small_recipe(
        {"name": "first", "num_envs": 8, "iterations": 50,
         "end_when": {"unassisted_success": 0.9, "hold_iterations": 2, "min_iterations": 3}},
        {"name": "second", "num_envs": 8, "iterations": 2}), "small")
    console = Console(record=True, width=400)
    run_recipe(recipe, tmp_path, env_factory=probe_env, console=console, progress=False)
    lines = progress_lines(console)
    first = [x for x in lines if "phase 1/2" in x]
    assert len(first) == 4  # iterations 1-2 are under min_iterations; 3 and 4 hold
    assert read_checkpoint(tmp_path / "checkpoints" / "latest.pt", "fallrec-train")["iteration"] == 6


def test_resume_between_phases_and_inside_one(tmp_path):
    """A crash after a phase's last checkpoint resumes at the next phase; a crash inside a phase resumes in it,
    with its episode windows (the end condition's input) as they were at the checkpoint."""
    recipe = recipe_from_dict(small_recipe(
        {"name": "first", "num_envs": 8, "iterations": 3},
        {"name": "second", "num_envs": 16, "iterations": 5}), "small")
    crash = {"steps": None}

    class Crash(ProbeEnv):
        def step(self, actions):
            if crash["steps"] is not None:
                crash["steps"] -= 1
                if crash["steps"] < 0:
                    raise RuntimeError("power cut")
            return super().step(actions)

    def factory(cfg, num_envs, seed):
        if num_envs == 16 and crash["steps"] is None:
            raise RuntimeError("power cut before phase 2")
        return Crash(cfg, num_envs, seed)

    with pytest.raises(RuntimeError, match="before phase 2"):
        run_recipe(recipe, tmp_path, env_factory=factory, console=Console(record=True), progress=False)
    done = read_checkpoint(tmp_path / "checkpoints" / "latest.pt", "fallrec-train")
    assert done["iteration"] == 3 and done["recipe_phase"]["done"] and done["recipe_phase"]["index"] == 0
    crash["steps"] = 8 * 3 + 4  # inside phase 2's 4th iteration (it 7; 8 steps each), after the checkpoint at 6
    with pytest.raises(RuntimeError, match="power cut"):
        run_recipe(recipe, tmp_path, resume=True, env_factory=factory, console=Console(record=True), progress=False)
    inside = read_checkpoint(tmp_path / "checkpoints" / "latest.pt", "fallrec-train")
    assert inside["iteration"] == 6 and inside["recipe_phase"] == {
        "recipe": "small", "index": 1, "name": "second", "start_iteration": 3, "held": 0, "done": False,
        "budget_spent": False, "checks": []}
    assert len(inside["episode_stats"]["unassisted"]) > 0
    # the training compute counts on across the phase change and the crash, from iteration 0
    assert inside["compute"]["since_iteration"] == 0 and inside["compute"]["seconds"] > done["compute"]["seconds"] > 0
    crash["steps"] = None
    console = Console(record=True, width=400)
    run_recipe(recipe, tmp_path, resume=True, env_factory=probe_env, console=console, progress=False)
    lines = progress_lines(console)
    assert [int(x.split()[1]) for x in lines] == [7, 8] and all("phase 2/2 second" in x for x in lines)
    final = read_checkpoint(tmp_path / "checkpoints" / "latest.pt", "fallrec-train")
    assert final["compute"]["seconds"] > inside["compute"]["seconds"] and final["compute"]["since_iteration"] == 0
    console = Console(record=True, width=400)
    run_recipe(recipe, tmp_path, resume=True, env_factory=probe_env, console=console, progress=False)
    assert "every phase of recipe 'small' is done" in console.export_text()


def test_cli_recipe_run_survives_kill_9_inside_its_second_phase(tmp_path):
    """The real CLI on the real env: `fallrec-train --recipe tiny.toml`, SIGKILL inside phase 2, `--resume`."""
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "fallrec.training.rl.train", "--no-compile", "--threads", "1", "--out", str(out)]
    proc = subprocess.Popen([*cmd, "--recipe", str(TINY)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    lines, deadline = [], time.time() + 300
    while time.time() < deadline:
        line = proc.stdout.readline()
        if not line and proc.poll() is not None:
            break
        lines.append(line)
        if line.startswith("it ") and int(line.split()[1]) >= 8:
            break
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    text = "".join(lines)
    assert "phase 2/2 second" in text, text
    saved = read_checkpoint(out / "checkpoints" / "latest.pt", "fallrec-train")
    assert saved["recipe_phase"]["index"] == 1 and 8 - saved["iteration"] <= 2, text  # save_interval 2
    resumed = subprocess.run([*cmd, "--resume"], capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    its = [x for x in resumed.stdout.splitlines() if x.startswith("it ")]
    assert int(its[0].split()[1]) == saved["iteration"] + 1 and int(its[-1].split()[1]) == 11
    assert all("phase 2/2 second" in x for x in its)
    assert (out / "policy.onnx").is_file()


# ------------------------------------------------------------------------------------------- revisions


def _progress(index: int, start: int, done: bool = False) -> PhaseProgress:
    return PhaseProgress("small", index, ["first", "second"][index], start, done=done)


def test_a_revision_may_change_what_has_not_run_and_nothing_that_has():
    base = small_recipe({"name": "first", "num_envs": 8, "iterations": 10},
                        {"name": "second", "num_envs": 8, "iterations": 5})
    old = recipe_from_dict(base, "small")

    def revised(**changes):
        data = json.loads(json.dumps(base))
        for index, fields in changes.items():
            data["phases"][int(index[1:])].update(fields)
        return recipe_from_dict(data, "small")

    # inside phase 1 at iteration 4: its cap and end rule, and phase 2, may change
    check_revision(old, revised(p0={"iterations": 6, "end_when": {"unassisted_success": 0.5}},
                                p1={"stages": ["polish"], "num_envs": 16}), _progress(0, 0), 4)
    with pytest.raises(RecipeError, match="its stages, `set` and robots may not change"):
        check_revision(old, revised(p0={"stages": ["polish"]}), _progress(0, 0), 4)
    with pytest.raises(RecipeError, match="its stages, `set` and robots may not change"):
        check_revision(old, revised(p0={"num_envs": 16}), _progress(0, 0), 4)
    with pytest.raises(RecipeError, match="would end at iteration 4, the run is at 4"):
        check_revision(old, revised(p0={"iterations": 4}), _progress(0, 0), 4)
    # phase 1 done: its settings stay (its cap and rule may change, the record keeps the old); phase 2 is free
    check_revision(old, revised(p0={"iterations": 12}, p1={"stages": ["polish"]}), _progress(0, 0, done=True), 10)
    with pytest.raises(RecipeError, match="'first' has trained; its stages"):
        check_revision(old, revised(p0={"stages": ["polish"]}), _progress(0, 0, done=True), 10)
    with pytest.raises(RecipeError, match="keeps the recipe's name"):
        check_revision(old, recipe_from_dict(base, "other"), _progress(0, 0), 4)
    with pytest.raises(RecipeError, match="`set` changed"):
        check_revision(old, recipe_from_dict({**base, "set": {**SMALL, "algo.entropy_coef": 0.0}}, "small"),
                       _progress(0, 0), 4)


def test_resume_under_a_revised_recipe_continues_and_keeps_the_old_one_on_record(tmp_path):
    old = recipe_from_dict(small_recipe({"name": "first", "num_envs": 8, "iterations": 8},
                                        {"name": "second", "num_envs": 8, "iterations": 2}), "small")
    with pytest.raises(RuntimeError, match="power cut"):
        run_recipe(old, tmp_path, env_factory=crash_at_step(8 * 4 + 3), console=Console(record=True), progress=False)
    new = recipe_from_dict(small_recipe({"name": "first", "num_envs": 8, "iterations": 6},
                                        {"name": "second", "num_envs": 16, "iterations": 3}), "small")
    console = Console(record=True, width=400)
    run_recipe(new, tmp_path, resume=True, env_factory=probe_env, console=console, progress=False)
    lines = progress_lines(console)
    assert [int(x.split()[1]) for x in lines] == [5, 6, 7, 8, 9]  # phase 1 to its new cap 6, phase 2 three more
    assert all("phase 2/2" in x for x in lines[2:])
    config = json.loads((tmp_path / "config.json").read_text())
    assert config["recipe"]["phases"][0]["iterations"] == 6 and config["run"]["num_envs"] == 16
    [revision] = config["recipe_revisions"]
    assert revision["iteration"] == 4 and revision["recipe"]["phases"][0]["iterations"] == 8


def test_a_revision_reopens_a_phase_after_the_next_one_began_and_saved_nothing(tmp_path):
    """Stopped in the next phase's first iteration (config.json names it, no checkpoint holds it): a revision that
    raises the ended phase's cap continues that phase from its last checkpoint, then runs the next one."""
    phases = ({"name": "first", "num_envs": 8, "iterations": 3}, {"name": "second", "num_envs": 16, "iterations": 2})
    old = recipe_from_dict(small_recipe(*phases), "small")
    steps = SMALL["algo.num_steps_per_env"]
    with pytest.raises(RuntimeError, match="power cut"):
        run_recipe(old, tmp_path, env_factory=crash_at_step(3 * steps + 1), console=Console(record=True),
                   progress=False)
    assert json.loads((tmp_path / "config.json").read_text())["phase"]["index"] == 1
    new = recipe_from_dict(small_recipe({**phases[0], "iterations": 5}, phases[1]), "small")
    console = Console(record=True, width=400)
    run_recipe(new, tmp_path, resume=True, env_factory=probe_env, console=console, progress=False)
    lines = progress_lines(console)
    assert [int(x.split()[1]) for x in lines] == [4, 5, 6, 7]
    assert all("phase 1/2 first" in x for x in lines[:2]) and all("phase 2/2 second" in x for x in lines[2:])
    # without the revision the same stop resumes inside the next phase, as before
    other = tmp_path / "other"
    with pytest.raises(RuntimeError, match="power cut"):
        run_recipe(old, other, env_factory=crash_at_step(3 * steps + 1), console=Console(record=True),
                   progress=False)
    console = Console(record=True, width=400)
    run_recipe(old, other, resume=True, env_factory=probe_env, console=console, progress=False)
    assert [int(x.split()[1]) for x in progress_lines(console)] == [4, 5]


def test_recipe_update_is_checked_before_training(tmp_path):
    path = tmp_path / "rev.toml"
    path.write_text(TINY.read_text())
    out = tmp_path / "run"
    recipe = load_recipe(str(path))
    with pytest.raises(RuntimeError, match="power cut"):
        run_recipe(recipe, out, env_factory=crash_at_step(8 * 2 + 3), console=Console(record=True), progress=False)
    path.write_text(TINY.read_text().replace('name = "first"\nnum_envs = 8', 'name = "first"\nnum_envs = 4'))
    args = build_parser().parse_args(["--out", str(out), "--resume", "--recipe-update", "--recipe", str(path)])
    with pytest.raises(RecipeError, match="robots may not change"):
        _recipe_run(args)
    args = build_parser().parse_args(["--out", str(out), "--recipe-update"])
    with pytest.raises(ValueError, match="pass it with --resume"):
        _recipe_run(args)


def test_a_phase_is_over_by_what_it_stored_under_its_own_or_a_revised_rule():
    """PhaseProgress.over reads `done` again under a (revised) phase: the same rule gives done back; a raised cap
    or a changed rule lets a phase that ended go on; a spent budget never does."""
    def ended(**fields) -> PhaseProgress:
        return PhaseProgress("small", 0, "first", 100, done=True, **fields)

    capped = Phase("first", iterations=50)
    assert ended().over(capped, 150) and not ended().over(Phase("first", iterations=80), 150)
    assert ended(budget_spent=True).over(Phase("first", iterations=80), 120)
    probe = Phase("first", iterations=80, end_when=EndCondition(unassisted_success=0.5, hold_iterations=3))
    assert ended(held=3).over(probe, 120) and not ended(held=2).over(probe, 120)
    level = Phase("first", iterations=80, end_when=EndCondition(check_success=0.8))
    assert ended(checks=[[110, 0.6], [120, 0.85]]).over(level, 120)
    assert not ended(checks=[[110, 0.6], [120, 0.85]]).over(
        Phase("first", iterations=80, end_when=EndCondition(check_success=0.9)), 120)
    plateau = Phase("first", iterations=80, end_when=EndCondition(check_plateau=2))
    flat = [[110, 0.5], [120, 0.5], [130, 0.5], [140, 0.505]]
    assert ended(checks=flat).over(plateau, 140)
    assert not ended(checks=flat).over(Phase("first", iterations=80, end_when=EndCondition(check_plateau=3)), 140)
    assert not ended(checks=flat).over(
        Phase("first", iterations=80, end_when=EndCondition(check_plateau=2, min_iterations=60)), 140)
    assert not PhaseProgress("small", 0, "first", 100).over(capped, 150)  # not done: nothing to read again


def test_a_revision_that_raises_the_cap_of_the_phase_that_ran_to_it_continues_that_phase(tmp_path):
    """A finished run whose last phase ran its cap: resumed under the same recipe it has nothing left; under a
    revision with a higher cap (or a rule it never met) that phase goes on, from the same checkpoint."""
    phases = ({"name": "first", "num_envs": 8, "iterations": 3}, {"name": "second", "num_envs": 8, "iterations": 2})
    old = recipe_from_dict(small_recipe(*phases), "small")
    run_recipe(old, tmp_path, env_factory=probe_env, console=Console(record=True), progress=False)
    console = Console(record=True, width=400)
    run_recipe(old, tmp_path, resume=True, env_factory=probe_env, console=console, progress=False)
    assert "every phase of recipe 'small' is done" in console.export_text() and not progress_lines(console)
    new = recipe_from_dict(small_recipe(phases[0], {**phases[1], "iterations": 4}), "small")
    check_revision(old, new, PhaseProgress.from_state(
        read_checkpoint(tmp_path / "checkpoints" / "latest.pt", "fallrec-train")["recipe_phase"]), 5)
    console = Console(record=True, width=400)
    run_recipe(new, tmp_path, resume=True, env_factory=probe_env, console=console, progress=False)
    lines = progress_lines(console)
    assert [int(x.split()[1]) for x in lines] == [6, 7] and all("phase 2/2 second" in x for x in lines)
    saved = read_checkpoint(tmp_path / "checkpoints" / "latest.pt", "fallrec-train")
    assert saved["iteration"] == 7 and saved["recipe_phase"]["start_iteration"] == 3 and saved["recipe_phase"]["done"]
    assert (tmp_path / "policy.pt").is_file()
