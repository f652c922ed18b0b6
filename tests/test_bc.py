"""Behaviour-cloning warm start (rl/bc.py): recording planner get-ups, cloning the actor, the warm-start checkpoint
through the trainer's --init-from and recipe paths, DAgger's rounds (rl/dagger.py), and the errors for bad inputs.
Tiny: a few robots for 0.3 s of simulated time, tiny networks, the fake env where no physics is needed."""

from __future__ import annotations

import dataclasses
import hashlib
import json

import numpy as np
import pytest
import torch
from fake_env import FakeFallEnv, fake_env_factory
from rich.console import Console

from fallrec.training.planner import PlannerCfg, PredictiveSampler
from fallrec.training.rl import bc, dagger
from fallrec.training.rl.policy import DeterministicPolicy
from fallrec.training.rl.policy_io import TRAIN_FORMAT, CheckpointError, read_checkpoint
from fallrec.training.rl.ppo import MoEPPO
from fallrec.training.rl.presets import apply_overrides, config_diff, get_preset, preset_identity
from fallrec.training.rl.recipe import recipe_from_dict
from fallrec.training.rl.train import _recipe_run, build_parser, resolve_run_args
from fallrec.training.rl.trainer import Trainer, check_warm_start, run_recipe
from fallrec.training.sim.config import env_cfg_from_overrides
from fallrec.training.sim.env import FallRecoveryEnv
from fallrec.training.sim.trials import reset_to_postures

SIZES = {"policy.expert_hidden": (32, 16, 16), "policy.estimator_hidden": (32, 16), "critic_hidden": (32, 32),
         "algo.num_steps_per_env": 8, "algo.num_mini_batches": 2, "save_interval": 2}
SMALL_PLANNER = PlannerCfg(seed=0, num_candidates=8, hold_candidates=4, horizon_s=0.2)


def tiny_preset(**env):
    """The cpu preset with tiny networks (the recipe tests' sizes) and a small pose bank."""
    preset = get_preset("cpu")
    env = {f"env.{k}": v for k, v in env.items()}
    apply_overrides(preset, {**SIZES, "env.resets.bank_size_per_posture": 32, **env})
    return preset


# ----------------------------------------------------------------------------------------------- recording


@pytest.fixture(scope="module")
def recording():
    """4 robots, 0.3 s: two supine (cannot get up that fast: dropped) and two standing (kept after a 0.1 s hold);
    every planner call logged. Flat ground so that the standing starts stand."""
    calls = []

    class Logged(PredictiveSampler):
        def act(self, ids=None):
            out = super().act(ids)
            calls.append((np.array(ids), out.copy()))
            return out

    preset = tiny_preset(**{"terrain.slope_fraction": 0.0})
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(bc, "PredictiveSampler", Logged)
        data = bc.record_dataset(preset, 4, 0.3, seed=3, hold_s=0.1, nthread=1, planner_cfg=SMALL_PLANNER,
                                 postures=("supine", "stand"), log=lambda _: None)
    return preset, data, calls


def test_recording_keeps_whole_getups_with_the_planners_actions(recording):
    preset, data, calls = recording
    meta, summary = data.meta, data.meta["summary"]
    kept = meta["robot_ids"]
    assert kept and set(kept) <= {1, 3} and list(data.posture) == ["stand"] * len(kept)
    assert summary["kept"] == len(kept) and summary["never_stood"] == 2  # the supine robots, in 0.3 s
    assert sum(summary[k] for k in ("kept", "unstable", "never_stood", "fell_after_standing",
                                    "not_held_in_time")) == 4
    s = data.num_steps
    assert data.obs["policy"].shape == (s, 540) and data.obs["height"].shape == (s, 1)
    assert data.actions.shape == (s, 10) and data.actions.dtype == np.float32 and data.getup.shape == (s,)
    assert meta["layout"]["groups"] == {"policy": [540], "height": [1]} and meta["preset"] == "cpu"
    assert meta["env"]["curriculum"]["assist_force"] is False and meta["env"]["randomization"]["enabled"]
    lengths = np.bincount(data.getup)
    assert (lengths >= 5).all() and lengths.sum() == s  # each at least its 5-step hold
    for g, robot in enumerate(kept):  # the planner's action for that robot at that step, as float32
        rows = np.flatnonzero(data.getup == g)
        planned = [out[ids == robot][0] for ids, out in calls[:len(rows)]]
        np.testing.assert_array_equal(data.actions[rows], np.array(planned, np.float32))

    # Replaying the recorded actions in the same env gives the recorded observations (taken before each step).
    env = FallRecoveryEnv(bc.recording_env_cfg(preset, 1), num_envs=4, seed=3)
    reset_to_postures(env, ["supine", "stand"] * 2)
    obs = env.get_observations()
    for t in range(lengths.max()):
        actions = np.zeros((4, 10), np.float32)
        for g, robot in enumerate(kept):
            rows = np.flatnonzero(data.getup == g)
            if t < len(rows):
                np.testing.assert_array_equal(data.obs["policy"][rows[t]], obs["policy"][robot].numpy())
                np.testing.assert_array_equal(data.obs["height"][rows[t]], obs["height"][robot].numpy())
                actions[robot] = data.actions[rows[t]]
        obs = env.step(torch.from_numpy(actions))[0]
    env.close()


def test_dataset_round_trips_through_its_file(recording, tmp_path):
    _, data, _ = recording
    loaded = bc.GetupDataset.load(data.save(tmp_path / "d.npz"))
    assert loaded.meta == json.loads(json.dumps(data.meta))
    for name in ("actions", "getup", "posture", "first_stand_s"):
        np.testing.assert_array_equal(getattr(loaded, name), getattr(data, name))
    for group in bc.GROUPS:
        np.testing.assert_array_equal(loaded.obs[group], data.obs[group])


def test_a_recording_in_which_no_robot_gets_up_is_an_error():
    with pytest.raises(bc.BCError, match="no robot of 2 passed the success rule"):
        bc.record_dataset(tiny_preset(), 2, 0.1, hold_s=0.1, nthread=1, planner_cfg=SMALL_PLANNER,
                          log=lambda _: None)


# ------------------------------------------------------------------------------------------------ cloning


def synthetic_dataset(preset, getups: int = 12, steps: int = 30, seed: int = 0) -> bc.GetupDataset:
    """Observations of the fake env's layout whose 'planner action' and height are smooth functions of them."""
    rng = np.random.default_rng(seed)
    n = getups * steps
    frame = rng.normal(0.3, 2.0, (n, 36))  # off-centre and wide: the normalizer matters
    policy = (np.tile(frame, 15) + rng.normal(0, 0.05, (n, 540))).astype(np.float32)  # a 15-frame history
    actions = np.tanh(frame @ rng.normal(0, 1 / np.sqrt(36), (36, 10))).astype(np.float32)
    height = (0.25 + 0.05 * np.tanh(frame[:, -1:])).astype(np.float32)
    env = FakeFallEnv(env_cfg_from_overrides(preset.env_overrides), 1)
    meta = {"format": bc.DATASET_FORMAT, "version": bc.DATASET_VERSION, "preset": preset.name, "seed": seed,
            "layout": bc.obs_layout(env, env.get_observations()),
            "env": bc.env_identity(bc.recording_env_cfg(preset))}
    return bc.GetupDataset({"policy": policy, "height": height}, actions,
                           np.repeat(np.arange(getups), steps).astype(np.int32),
                           np.array(["supine", "prone", "left", "right"] * (getups // 4)),
                           np.full(getups, 1.0), meta)


def test_fit_lowers_the_loss_and_the_clone_matches_the_planner_better_than_a_fresh_actor():
    preset = tiny_preset()
    data = synthetic_dataset(preset)
    alg, history = bc.fit_clone(data, preset, bc.FitCfg(epochs=25, batch_size=64, learning_rate=3e-3),
                                env_factory=fake_env_factory, log=lambda _: None)
    first, last = history[0], history[-1]
    assert [h["epoch"] for h in history] == list(range(26))
    assert last["train"]["action_mse"] < 0.5 * first["train"]["action_mse"]
    assert last["validation"]["action_mse"] < first["validation"]["action_mse"]
    assert last["train"]["height_mse"] < first["train"]["height_mse"]
    train, val = data.split(0.1, 0)
    held_out = set(data.getup[val].tolist())
    assert len(held_out) == 1 and held_out.isdisjoint(data.getup[train].tolist())  # whole get-ups held out
    assert int(alg.actor.obs_normalizer.count) == len(train)
    assert torch.allclose(alg.actor.distribution.std_param, torch.full((10,), preset.policy.init_std))

    x, y = torch.from_numpy(data.obs["policy"][val]), torch.from_numpy(data.actions[val])
    torch.manual_seed(0)
    fresh = MoEPPO.build(FakeFallEnv(num_envs=1).get_observations(), 1, 10, preset.policy, preset.algo,
                         preset.critic_hidden)
    with torch.no_grad():
        cloned_err = (DeterministicPolicy.from_actor(alg.actor)(x)[0] - y).square().mean()
        fresh_err = (DeterministicPolicy.from_actor(fresh.actor)(x)[0] - y).square().mean()
    assert cloned_err < 0.7 * fresh_err


@pytest.fixture
def warm_start(tmp_path):
    """A warm-start checkpoint of the tiny preset, fitted on the synthetic dataset (fake env)."""
    preset = tiny_preset()
    path = synthetic_dataset(preset).save(tmp_path / "data.npz")
    out, _ = bc.fit_to_checkpoint(path, preset, tmp_path / "bc" / "bc.pt", bc.FitCfg(epochs=2, seed=5),
                                  env_factory=fake_env_factory, log=lambda _: None)
    return out


def test_the_checkpoint_starts_a_run_through_init_from(warm_start, tmp_path):
    data = read_checkpoint(warm_start, TRAIN_FORMAT)
    assert data["iteration"] == 0 and data["total_samples"] == 0 and data["env_state"] == {}
    assert data["warm_start"]["method"] == "behaviour_cloning" and data["warm_start"]["validation_getups"] == 1
    assert not data["alg"]["optimizer_state_dict"]["state"]  # fresh optimizer
    child = tmp_path / "child"
    args = build_parser().parse_args(["--init-from", str(warm_start), "--num-envs", "8", "--out", str(child)])
    preset, num_envs, seed = resolve_run_args(args)
    assert (preset.name, num_envs, seed) == ("cpu", 8, 5) and preset.policy == tiny_preset().policy
    trainer = Trainer(preset, child, num_envs, seed, env_factory=fake_env_factory, export_on_finish=False,
                      init_from=warm_start, console=Console(quiet=True))
    assert trainer.iteration == 0 and trainer.warm_start == data["warm_start"]
    for name, module in (("actor_state_dict", trainer.alg.actor), ("critic_state_dict", trainer.alg.critic)):
        for k, v in module.state_dict().items():
            torch.testing.assert_close(v, data["alg"][name][k], msg=k)
    trainer.learn(2, progress=False)
    trainer.close()
    config = json.loads((child / "config.json").read_text())
    assert config["init_from"]["checkpoint"] == str(warm_start)
    assert config["warm_start"]["method"] == "behaviour_cloning"
    assert read_checkpoint(child / "checkpoints" / "latest.pt", TRAIN_FORMAT)["warm_start"] == data["warm_start"]


def test_a_recipe_runs_its_phases_from_the_checkpoint(warm_start, tmp_path):
    recipe = recipe_from_dict({"preset": "cpu", "set": dict(SIZES),
                               "phases": [{"name": "learn", "num_envs": 8, "iterations": 2}]}, "small")
    run = tmp_path / "run"
    run_recipe(recipe, run, seed=1, env_factory=fake_env_factory, console=Console(quiet=True), progress=False,
               warm_start=warm_start)
    latest = read_checkpoint(run / "checkpoints" / "latest.pt", TRAIN_FORMAT)
    assert latest["iteration"] == 2 and latest["warm_start"]["method"] == "behaviour_cloning"
    assert json.loads((run / "config.json").read_text())["warm_start"] == latest["warm_start"]
    # The CLI accepts --init-from with a recipe for a warm start only, and not with --resume.
    parse = build_parser().parse_args
    assert _recipe_run(parse(["--recipe", "scratch", "--init-from", str(warm_start), "--out", str(tmp_path / "x")]))
    with pytest.raises(CheckpointError, match="a recipe starts from a warm start"):
        _recipe_run(parse(["--recipe", "scratch", "--init-from", str(run / "checkpoints" / "latest.pt"),
                           "--out", str(tmp_path / "y")]))
    with pytest.raises(ValueError, match="only --resume"):
        _recipe_run(parse(["--resume", "--init-from", str(warm_start), "--out", str(run)]))


def test_a_recipe_with_a_warm_start_records_and_clones_first_and_a_resume_reuses_them(tmp_path, monkeypatch):
    recipe = recipe_from_dict({"preset": "cpu", "set": dict(SIZES),
                               "warm_start": {"robots": 12, "seconds": 1.0, "epochs": 2},
                               "phases": [{"name": "learn", "num_envs": 8, "iterations": 2}]}, "small")
    recorded = []

    def record(preset, robots, seconds, seed, hold_s, log=None):  # the planner's get-ups: synthetic here
        recorded.append((preset.name, robots, seconds, seed, hold_s))
        return synthetic_dataset(preset, getups=robots)

    monkeypatch.setattr(bc, "record_dataset", record)
    run = tmp_path / "run"
    quiet = {"env_factory": fake_env_factory, "console": Console(quiet=True), "progress": False}
    run_recipe(recipe, run, seed=3, **quiet)
    assert recorded == [("small:learn", 12, 1.0, 3, 1.0)]
    clone = read_checkpoint(run / "warm_start" / "bc.pt", TRAIN_FORMAT)
    assert clone["iteration"] == 0 and clone["warm_start"]["fit"]["epochs"] == 2
    assert clone["warm_start"]["dataset"] == str(run / "warm_start" / "getups.npz")
    latest = read_checkpoint(run / "checkpoints" / "latest.pt", TRAIN_FORMAT)
    assert latest["iteration"] == 2 and latest["warm_start"] == clone["warm_start"]
    # Killed after the clone, before the first checkpoint: --resume starts phase 1 from the clone, recording nothing.
    (run / "checkpoints" / "latest.pt").unlink()
    for old in (run / "checkpoints").glob("model_*.pt"):
        old.unlink()
    run_recipe(recipe, run, seed=3, resume=True, **quiet)
    assert len(recorded) == 1
    assert read_checkpoint(run / "checkpoints" / "latest.pt", TRAIN_FORMAT)["warm_start"] == clone["warm_start"]


# --------------------------------------------------------------------------------------------- bad inputs


def test_bad_dataset_files_are_named(tmp_path):
    with pytest.raises(bc.BCError, match="no such dataset file"):
        bc.GetupDataset.load(tmp_path / "missing.npz")
    (tmp_path / "text.npz").write_text("not a zip")
    with pytest.raises(bc.BCError, match="not a dataset .npz"):
        bc.GetupDataset.load(tmp_path / "text.npz")
    np.savez(tmp_path / "other.npz", x=np.zeros(3))
    with pytest.raises(bc.BCError, match="no metadata"):
        bc.GetupDataset.load(tmp_path / "other.npz")
    data = synthetic_dataset(tiny_preset(), getups=4, steps=3)
    data.getup = data.getup[::-1].copy()
    path = data.save(tmp_path / "shuffled.npz")
    with pytest.raises(bc.BCError, match="not grouped by get-up"):
        bc.GetupDataset.load(path)


def test_a_dataset_of_another_layout_or_preset_is_refused():
    preset = tiny_preset()
    data = synthetic_dataset(preset, getups=4, steps=3)
    data.meta["layout"]["groups"]["policy"] = [500]
    with pytest.raises(bc.BCError, match=r"layout does not fit preset cpu's env: groups.policy: dataset \[500\], "
                                         r"preset \[540\]"):
        bc.fit_clone(data, preset, env_factory=fake_env_factory, log=lambda _: None)
    other = tiny_preset(**{"randomization.friction": (0.5, 1.0)})
    other.name = "cpu-grippy"
    data = synthetic_dataset(other, getups=4, steps=3)
    with pytest.raises(bc.BCError, match=r"recorded with preset 'cpu-grippy', whose env differs from 'cpu'.*"
                                         r"randomization.friction"):
        bc.fit_clone(data, preset, env_factory=fake_env_factory, log=lambda _: None)


def test_reward_settings_are_not_part_of_a_recording():
    """The planner acts on its own cost: presets that differ only in their rewards (Table III's no-phi and
    no-adaptive rows) record the same get-ups, under one key, and fit each other's datasets, old ones included
    (written with the reward settings in their `env`). A change of physics still parts them."""
    def sized(name):
        preset = get_preset(name)
        apply_overrides(preset, {**SIZES, "env.resets.bank_size_per_posture": 32})
        return preset

    ours, no_phi, no_adaptive = sized("cpu"), sized("no-phi"), sized("no-adaptive")
    assert env_cfg_from_overrides(no_phi.env_overrides).rewards != env_cfg_from_overrides(ours.env_overrides).rewards
    key = bc.recording_key(ours, 192, 6.0, 0, 1.0)
    assert bc.recording_key(no_phi, 192, 6.0, 0, 1.0) == bc.recording_key(no_adaptive, 192, 6.0, 0, 1.0) == key
    grippy = tiny_preset(**{"randomization.friction": (0.5, 1.0)})
    assert bc.recording_key(grippy, 192, 6.0, 0, 1.0) != key
    assert bc.recording_key(ours, 192, 6.0, 1, 1.0) != key

    data = synthetic_dataset(no_phi, getups=8, steps=3)
    data.meta["env"] = dataclasses.asdict(bc.recording_env_cfg(no_phi))  # an older dataset: every field
    assert "rewards" in data.meta["env"]
    alg, _ = bc.fit_clone(data, ours, bc.FitCfg(epochs=1, batch_size=8), env_factory=fake_env_factory,
                          log=lambda _: None)
    assert alg is not None


def test_a_recording_outlives_env_fields_added_after_it(monkeypatch):
    """An EnvCfg field added later, at a default that keeps the old behaviour (stuck_replay.record_slopes once
    invalidated every recording and stopped the Table III campaign): a dataset whose stored env lacks it still
    fits, and the recording key does not depend on it. A field set away from its default still parts them."""
    preset = tiny_preset()
    data = synthetic_dataset(preset, getups=4, steps=3)
    del data.meta["env"]["stuck_replay"]["record_slopes"]  # recorded before the field existed
    bc.check_dataset(data, preset, data.meta["layout"], "old.npz")
    data.meta["env"]["stuck_replay"]["fraction"] = 0.5  # a real difference is still one
    with pytest.raises(bc.BCError, match="stuck_replay.fraction: dataset 0.5"):
        bc.check_dataset(data, preset, data.meta["layout"], "old.npz")

    key = bc.recording_key(preset, 192, 6.0, 0, 1.0)
    identity = bc.env_identity

    def with_a_new_field(cfg):  # EnvCfg as if it had gained a field, at its default, since the key above
        fields = identity(cfg)
        fields["stuck_replay"] = {**fields["stuck_replay"], "a_new_switch": False}
        return fields

    monkeypatch.setattr(bc, "env_identity", with_a_new_field)
    assert bc.recording_key(preset, 192, 6.0, 0, 1.0) == key
    moved = tiny_preset(**{"stuck_replay.record_slopes": True})
    assert bc.recording_key(moved, 192, 6.0, 0, 1.0) != key


def test_cli_errors_are_one_line_and_exit_2(tmp_path, capsys):
    def error(argv):
        assert bc.main(argv) == 2
        return capsys.readouterr().err

    out = ["--out", str(tmp_path / "d.npz")]
    assert "need robots >= 1" in error(["record", "--robots", "0", "--seconds", "1", *out])
    assert "need robots >= 1, seconds > 0" in error(["record", "--robots", "2", "--seconds", "0", *out])
    assert "is an .npz file" in error(["record", "--robots", "2", "--seconds", "1", "--out", str(tmp_path / "d")])
    assert "unknown preset 'bogus'" in error(["record", "--preset", "bogus", "--robots", "2", "--seconds", "1", *out])
    assert "HoST's env rescales" in error(["record", "--preset", "host", "--robots", "2", "--seconds", "1", *out])
    fit = ["fit", "--out", str(tmp_path / "bc.pt")]
    assert "no such dataset file" in error([*fit, "--data", str(tmp_path / "nope.npz")])
    (tmp_path / "bc.pt").write_text("")
    assert "already exists" in error([*fit, "--data", str(tmp_path / "nope.npz")])
    assert "need epochs >= 1" in error(["fit", "--data", "x.npz", "--out", str(tmp_path / "b.pt"), "--epochs", "0"])


# ------------------------------------------------------------------------------------------------- DAgger


@pytest.fixture(scope="module")
def dagger_run(tmp_path_factory):
    """Two tiny DAgger rounds (4 robots, 0.2 s, a label every 3 steps) from a clone of the synthetic dataset;
    every planner label() and act() call logged, per round (collect resets the planner at a round's start)."""
    tmp = tmp_path_factory.mktemp("dagger")
    preset = tiny_preset()
    data_path = synthetic_dataset(preset).save(tmp / "data.npz")
    init, _ = bc.fit_to_checkpoint(data_path, preset, tmp / "bc.pt", bc.FitCfg(epochs=2, seed=5),
                                   env_factory=fake_env_factory, log=lambda _: None)
    rounds: list[dict[str, list]] = []

    class Logged(PredictiveSampler):
        def reset(self, ids=None):
            rounds.append({"label": [], "act": []})
            super().reset(ids)

        def label(self, ids=None, iterations=None):
            obs = self.env.get_observations()
            out = super().label(ids, iterations)
            rounds[-1]["label"].append((np.array(ids), {g: obs[g].numpy()[ids] for g in bc.GROUPS}, out.copy()))
            return out

        def act(self, ids=None):
            rounds[-1]["act"].append(np.array(ids))
            return super().act(ids)

    probe = torch.from_numpy(synthetic_dataset(preset, getups=4, steps=2, seed=9).obs["policy"])
    driving: list[torch.Tensor] = []  # each round's clone, on `probe`
    collect = dagger.collect

    def logged_collect(env, planner, policy, *args):
        with torch.no_grad():
            driving.append(policy(probe))
        return collect(env, planner, policy, *args)

    lines: list[str] = []
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(bc, "PredictiveSampler", Logged)
        mp.setattr(dagger, "collect", logged_collect)
        out, summaries = bc.dagger_to_checkpoint(
            data_path, init, preset, tmp / "run" / "dagger.pt",
            dagger.DaggerCfg(rounds=2, robots=4, seconds=0.2, label_every=3, beta=0.5, seed=1),
            bc.FitCfg(epochs=20, batch_size=64, learning_rate=3e-3, validation=0.0, seed=1),
            planner_cfg=SMALL_PLANNER, nthread=1, save_data=tmp / "union.npz", env_factory=fake_env_factory,
            log=lines.append)
    rounds[0]["probe"], rounds[1]["probe"] = probe, driving
    return preset, data_path, init, out, summaries, rounds, lines, tmp


def test_dagger_rounds_add_the_planners_labels_at_the_visited_states(dagger_run):
    preset, data_path, _, _, summaries, rounds, lines, tmp = dagger_run
    data, union = bc.GetupDataset.load(data_path), bc.GetupDataset.load(tmp / "union.npz")
    assert [s["beta"] for s in summaries] == [0.5, 0.25] and len(rounds) == 2
    assert union.num_steps == data.num_steps + sum(s["rows_added"] for s in summaries)
    assert union.obs["policy"].shape == (union.num_steps, 540) and union.obs["height"].shape == (union.num_steps, 1)
    assert union.actions.shape == (union.num_steps, 10) and union.actions.dtype == np.float32
    for group in bc.GROUPS:  # the original rows are kept as they were
        np.testing.assert_array_equal(union.obs[group][:data.num_steps], data.obs[group])
    np.testing.assert_array_equal(union.actions[:data.num_steps], data.actions)
    first = data.num_getups
    for summary, calls in zip(summaries, rounds, strict=True):
        assert summary["getups"] == [first, first + len(summary["robot_ids"])]
        first = summary["getups"][1]
        assert summary["labels"] == sum(len(ids) for ids, _, _ in calls["label"]) > 0
        assert len(calls["label"]) == 3 + 1  # steps 0, 3, 6, 9 of 10 (nobody stands up within 0.2 s)
        # The planner acted (between labels) for exactly the robots it drives.
        acted = set(np.concatenate(calls["act"]).tolist()) if calls["act"] else set()
        assert acted == set(summary["planner_robots"]) and len(acted) == summary["planner_driven"]
        for g, robot in zip(range(*summary["getups"]), summary["robot_ids"], strict=True):
            rows = np.flatnonzero(union.getup == g)
            seen = [(obs, out[ids == robot][0]) for ids, obs, out in calls["label"] if robot in ids]
            assert len(rows) == len(seen)
            np.testing.assert_array_equal(union.actions[rows], np.array([out for _, out in seen], np.float32))
            for group in bc.GROUPS:  # the state the planner labelled: the env's observation at the label() call
                labelled = np.array([obs[group][np.flatnonzero(ids == robot)[0]] for ids, obs, _ in calls["label"]
                                     if robot in ids])
                np.testing.assert_array_equal(union.obs[group][rows], labelled)
    assert len(union.posture) == union.num_getups and np.isnan(union.first_stand_s[data.num_getups:]).all()
    assert union.meta["dagger"][0]["rounds"][1]["round"] == 1 and union.meta["preset"] == data.meta["preset"]
    assert any("labels at" in line and "ms each" in line for line in lines)  # the label cost, per round
    assert lines[0].startswith("DAgger: 2 rounds of 4 robots") and "at most 16 labels a round" in lines[0]
    assert not any(line.startswith("note:") for line in lines)  # --data is the dataset --init was fitted on
    bc.fit_clone(union, preset, bc.FitCfg(epochs=1), env_factory=fake_env_factory, log=lambda _: None)  # fit reads it


def test_the_refit_lowers_the_loss_on_the_new_rows(dagger_run):
    summaries = dagger_run[4]
    for s in summaries:
        assert s["new_rows_after"]["action_mse"] < 0.5 * s["new_rows_before"]["action_mse"]
        assert s["fit_final"]["train"]["action_mse"] < s["fit_start"]["train"]["action_mse"]


def test_each_round_is_driven_by_the_clone_refit_from_scratch_on_the_union_so_far(dagger_run):
    preset, data_path, init, out, summaries, rounds, _, tmp = dagger_run
    probe, driving = rounds[0]["probe"], rounds[1]["probe"]
    data, union = bc.GetupDataset.load(data_path), bc.GetupDataset.load(tmp / "union.npz")
    fit = bc.FitCfg(epochs=20, batch_size=64, learning_rate=3e-3, validation=0.0, seed=1)

    def mean_action(state):
        alg = bc.preset_alg(preset, 0, data, "data", fake_env_factory)
        alg.actor.load_state_dict(state)
        with torch.no_grad():
            return dagger.mean_action(alg.actor)(probe)

    def refit(getups):  # fit_clone on the first `getups` get-ups of the union
        rows = union.getup < getups
        part = bc.GetupDataset({g: v[rows] for g, v in union.obs.items()}, union.actions[rows], union.getup[rows],
                               union.posture[:getups], union.first_stand_s[:getups], union.meta)
        return bc.fit_clone(part, preset, fit, env_factory=fake_env_factory, log=lambda _: None)[0].actor.state_dict()

    torch.testing.assert_close(driving[0], mean_action(read_checkpoint(init, TRAIN_FORMAT)["alg"]["actor_state_dict"]))
    torch.testing.assert_close(driving[1], mean_action(refit(summaries[0]["getups"][1])))
    assert not torch.allclose(driving[0], driving[1])
    final = read_checkpoint(out, TRAIN_FORMAT)["alg"]["actor_state_dict"]
    torch.testing.assert_close(mean_action(final), mean_action(refit(union.num_getups)))


def test_the_dagger_checkpoint_is_a_warm_start(dagger_run, tmp_path):
    preset, data_path, init, out, summaries, _, _, tmp = dagger_run
    data = read_checkpoint(out, TRAIN_FORMAT)
    ws = data["warm_start"]
    assert data["iteration"] == 0 and data["env_state"] == {} and not data["alg"]["optimizer_state_dict"]["state"]
    assert ws["method"] == "dagger" and ws["rounds"] == 2 and ws["beta"] == 0.5 and ws["init_method"] == \
        "behaviour_cloning"
    assert ws["labels"] == sum(s["labels"] for s in summaries) and ws["dataset_sha256"] == \
        hashlib.sha256(data_path.read_bytes()).hexdigest()
    assert ws["aggregated_sha256"] == hashlib.sha256((tmp / "union.npz").read_bytes()).hexdigest()
    json.dumps(ws)  # config.json keeps it
    assert torch.allclose(data["alg"]["actor_state_dict"]["distribution.std_param"],
                          torch.full((10,), preset.policy.init_std))
    check_warm_start(out)  # the recipe path (fallrec-train --recipe R --init-from)
    assert _recipe_run(build_parser().parse_args(["--recipe", "scratch", "--init-from", str(out), "--out",
                                                  str(tmp_path / "x")]))
    trainer = Trainer(preset, tmp_path / "child", 8, 2, env_factory=fake_env_factory, export_on_finish=False,
                      init_from=out, console=Console(quiet=True))
    assert trainer.iteration == 0 and trainer.warm_start == ws
    for k, v in trainer.alg.actor.state_dict().items():
        torch.testing.assert_close(v, data["alg"]["actor_state_dict"][k], msg=k)
    trainer.learn(1, progress=False)
    trainer.close()
    assert json.loads((tmp_path / "child" / "config.json").read_text())["warm_start"]["method"] == "dagger"
    # ... and a DAgger checkpoint is an --init of another DAgger run
    assert dagger.read_init(out, preset)["warm_start"]["method"] == "dagger"


def test_dagger_takes_the_warm_starts_own_preset_when_none_is_named(dagger_run, tmp_path):
    # A recipe run's clone is fitted on a phase preset (e.g. "bc:learn") that --preset cannot name.
    preset, _, init, _, _, _, _, _ = dagger_run
    data = torch.load(init, weights_only=False)
    data["run"]["preset"]["name"] = "bc:learn"
    torch.save(data, tmp_path / "phase.pt")
    got = bc.init_preset(tmp_path / "phase.pt")
    assert got.name == "bc:learn"
    assert config_diff(preset_identity(got), {**preset_identity(preset), "name": "bc:learn"}) == []
    assert dagger.read_init(tmp_path / "phase.pt", got)["iteration"] == 0
    (tmp_path / "text.pt").write_text("not a checkpoint")
    with pytest.raises(bc.BCError, match="--init: "):
        bc.init_preset(tmp_path / "text.pt")


def test_bad_dagger_inputs_are_named_in_one_line(dagger_run, tmp_path, capsys):
    preset, data_path, init, _, _, _, _, _ = dagger_run
    cfg = dagger.DaggerCfg(rounds=1, robots=2, seconds=0.1)

    def error(**kwargs):
        args = {"data_path": data_path, "init_path": init, "preset": preset, "out": tmp_path / "d.pt", "cfg": cfg,
                "env_factory": fake_env_factory, "log": lambda _: None, **kwargs}
        with pytest.raises(bc.BCError) as err:
            bc.dagger_to_checkpoint(**args)
        assert "\n" not in str(err.value)
        return str(err.value)

    assert "--beta and --beta-decay must lie in [0, 1], got 1.5" in error(cfg=dagger.DaggerCfg(beta=1.5))
    assert "got -0.1" in error(cfg=dagger.DaggerCfg(beta=-0.1))
    assert "--rounds must be >= 1, got 0" in error(cfg=dagger.DaggerCfg(rounds=0))
    assert "label_every >= 1" in error(cfg=dagger.DaggerCfg(label_every=0))
    trained = torch.load(init, weights_only=False)
    trained["iteration"] = 7
    torch.save(trained, tmp_path / "trained.pt")
    assert "--init takes a warm start" in error(init_path=tmp_path / "trained.pt")
    del trained["warm_start"]
    trained["iteration"] = 0
    torch.save(trained, tmp_path / "plain.pt")
    assert "--init takes a warm start" in error(init_path=tmp_path / "plain.pt")
    (tmp_path / "text.pt").write_text("not a checkpoint")
    assert "--init: " in error(init_path=tmp_path / "text.pt")
    wider = tiny_preset()
    wider.policy.expert_hidden = (64, 16, 16)
    assert "a warm start of preset 'cpu', whose settings differ from 'cpu''s: policy.expert_hidden" in \
        error(preset=wider)
    other = tiny_preset(**{"randomization.friction": (0.5, 1.0)})
    other.name = "cpu-grippy"
    other_data = synthetic_dataset(other, getups=4, steps=3).save(tmp_path / "other.npz")
    assert "recorded with preset 'cpu-grippy', whose env differs from 'cpu'" in error(data_path=other_data)
    assert "is an .npz file" in error(save_data=tmp_path / "union.txt")
    (tmp_path / "d.pt").write_text("")
    assert "already exists" in error()
    # The CLI: exit 2, one line on stderr, before any simulation.
    for argv, message in ((["--beta", "2"], "must lie in [0, 1]"), (["--rounds", "0"], "--rounds must be >= 1"),
                          (["--threads", "0"], "--threads must be >= 1"),
                          (["--torch-threads", "0"], "--torch-threads must be >= 1")):
        assert bc.main(["dagger", "--data", str(data_path), "--init", str(init), "--out", str(tmp_path / "c.pt"),
                        *argv]) == 2
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1
