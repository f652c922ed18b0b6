"""Presets, the trainer (run dir, TensorBoard, atomic checkpoints, resume, SIGKILL), torchrun/gloo and learning."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import statistics
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from fake_env import FakeFallEnv, fake_env_factory

from fallrec.training.rl.export import export_checkpoint
from fallrec.training.rl.policy_io import CheckpointError, load_policy, read_checkpoint
from fallrec.training.rl.presets import (
    ABLATIONS,
    STAGES,
    VARIANTS,
    actor_parameters,
    get_preset,
    preset_names,
    preset_to_dict,
    saved_preset,
)
from fallrec.training.rl.train import build_parser, main, resolve_run_args
from fallrec.training.rl.trainer import IterationTimes, Trainer
from fallrec.training.sim.config import env_cfg_from_overrides
from fallrec.training.sim.host_rewards import HOST_GROUPS

TESTS_DIR = Path(__file__).resolve().parent
PYTHON = sys.executable


def tiny_preset(save_interval: int = 2):
    """The cpu preset shrunk so an iteration on the fake env takes a fraction of a second."""
    preset = get_preset("cpu")
    preset.policy.expert_hidden = (32, 16, 16)
    preset.policy.estimator_hidden = (32, 16)
    preset.critic_hidden = (32, 32)
    preset.algo.num_steps_per_env = 8
    preset.algo.num_learning_epochs = 2
    preset.algo.num_mini_batches = 2
    preset.save_interval = save_interval
    return preset


def tb_scalars(run_dir: Path) -> dict[str, list[tuple[int, float]]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_dir / "tb"))
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


# ------------------------------------------------------------------------------------------------ presets


def test_paper_preset_is_table_2():
    p = get_preset("paper")
    a = p.algo
    assert p.num_envs == 4096 and a.num_steps_per_env == 24
    assert (a.learning_rate, a.lam, a.gamma, a.clip_param, a.desired_kl, a.max_grad_norm) == (
        1e-3,
        0.95,
        0.99,
        0.2,
        0.01,
        1.0,
    )
    assert p.policy.num_experts == 6 and p.policy.expert_hidden == (512, 256, 128)
    assert p.policy.estimator_hidden == (256, 128) and p.policy.latent_dim == 8
    assert (a.lambda_balance, a.lambda_div, a.lambda_pi, a.lambda_v) == (0.03, 0.003, 1.0, 0.1)
    assert a.estimator_lr == 1e-3 and a.use_aux_loss and a.use_l2c2


def test_cpu_preset_keeps_the_method_and_changes_only_sizes():
    paper, cpu = preset_to_dict(get_preset("paper")), preset_to_dict(get_preset("cpu"))
    size_fields = {
        "num_envs",
        "expert_hidden",
        "estimator_hidden",
        "encoder_channels",
        "critic_hidden",
        "num_learning_epochs",
        "bf16_autocast",
        "l2c2_fraction",  # how much of each mini-batch eq. 13 sees (same loss in expectation)
        "overlap_collection",  # the next rollout collected beside the update (decoupled PPO)
        "name",
    }

    def flat(d, prefix=""):
        for k, v in d.items():
            yield from flat(v, f"{k}.") if isinstance(v, dict) else [(f"{prefix}{k}", v)]

    diff = {k for (k, v), (_, w) in zip(flat(paper), flat(cpu), strict=True) if v != w}
    assert {k.rsplit(".", 1)[-1] for k in diff} <= size_fields, diff


@pytest.mark.parametrize("name", list(VARIANTS))
def test_each_ablation_and_route_flips_exactly_its_fields(name):
    base, ablated = preset_to_dict(get_preset("cpu")), preset_to_dict(get_preset(name))
    base.pop("name"), ablated.pop("name")
    expected = VARIANTS[name][1]
    for path, value in expected.items():
        value = value(get_preset("cpu")) if callable(value) else value  # mlp-wide: sized from the base
        if path.startswith("env."):
            assert ablated["env_overrides"][path.removeprefix("env.")] == value
            ablated["env_overrides"].pop(path.removeprefix("env."))
        else:
            section, field = path.split(".")
            assert ablated[section][field] == value and base[section][field] != value
            ablated[section][field] = base[section][field]
    assert ablated == base
    assert get_preset(f"paper/{name}").num_envs == 4096


def test_mlp_wide_has_the_moe_actors_parameters_and_mlp_one_experts():
    """Table III's `w/o MoE` twice: mlp-wide at the MoE actor's parameter count (within 5 %), mlp at one expert's
    size (the estimator is in all three counts)."""
    counts = {n: actor_parameters(get_preset(n).policy) for n in ("cpu", "mlp-wide", "mlp")}
    assert counts == {"cpu": 263_627, "mlp-wide": 263_974, "mlp": 74_203}  # the numbers the report quotes
    assert abs(counts["mlp-wide"] / counts["cpu"] - 1) < 0.05
    assert get_preset("mlp").policy.expert_hidden == get_preset("cpu").policy.expert_hidden
    paper, wide = (actor_parameters(get_preset(n).policy) for n in ("paper", "paper/mlp-wide"))
    assert abs(wide / paper - 1) < 0.05 and get_preset("paper/mlp-wide").policy.kind == "mlp"


def test_host_preset_is_hosts_method_on_our_env():
    host = get_preset("host")
    assert host.policy.kind == "mlp" and not host.policy.use_height and host.algo.reward_groups == HOST_GROUPS
    assert host.algo.reward_group_weights == (2.5, 0.1, 1.0, 1.0) and host.algo.l2c2_u_low == -1.0
    assert host.algo.lambda_pi == pytest.approx(1 / 9) and host.algo.lambda_v == pytest.approx(1 / 90)
    cfg = env_cfg_from_overrides(host.env_overrides)
    assert cfg.host.enabled and cfg.action.mode == "current_offset" and cfg.action.scale == 1.0
    assert not cfg.curriculum.assist_force and not cfg.termination.fall_after_stand and cfg.probe_fraction > 0
    assert get_preset("paper/host").num_envs == 4096


def test_unknown_preset_lists_valid_names():
    with pytest.raises(ValueError, match="unknown preset 'bogus'") as err:
        get_preset("bogus")
    for name in ("paper", "cpu", "mlp", "experts8", "no-adaptive", "paper/no-cnn"):
        assert name in str(err.value)
    assert set(preset_names()) >= {"paper", "cpu", *ABLATIONS}


def test_env_overrides_reach_env_cfg():
    cfg = env_cfg_from_overrides(get_preset("no-phi").env_overrides)
    assert cfg.rewards.use_phi is False and cfg.rewards.adaptive_sigma is True
    assert env_cfg_from_overrides(get_preset("no-adaptive").env_overrides).rewards.adaptive_sigma is False
    reverse = env_cfg_from_overrides(get_preset("reverse").env_overrides)
    assert reverse.getup_starts.fraction > 0 and reverse.curriculum.assist_force is False
    with pytest.raises(ValueError, match="rewards.nope"):
        env_cfg_from_overrides({"rewards.nope": 1})


def test_cli_help_lists_presets_and_rejects_unknown():
    out = subprocess.run(
        [PYTHON, "-m", "fallrec.training.rl.train", "--help"], capture_output=True, text=True, check=True
    ).stdout
    for name in ("paper", "cpu", *VARIANTS):
        assert name in out
    bad = subprocess.run(
        [PYTHON, "-m", "fallrec.training.rl.train", "--preset", "bogus", "--out", "/tmp/x"],
        capture_output=True, text=True,
    )
    assert bad.returncode == 2 and "valid presets" in bad.stdout


# ------------------------------------------------------------------------------------------------ trainer


def test_run_directory_contents(tmp_path):
    out = tmp_path / "run"
    short_episodes = lambda cfg, n, seed: FakeFallEnv(cfg, n, seed, episode_length=10)  # noqa: E731
    Trainer(tiny_preset(save_interval=2), out, 16, 0, env_factory=short_episodes).learn(3)
    config = json.loads((out / "config.json").read_text())
    assert config["run"]["preset"]["policy"]["num_experts"] == 6 and config["run"]["num_envs"] == 16
    assert "rewards" in config["env"]
    ckpts = sorted(p.name for p in (out / "checkpoints").iterdir())
    assert ckpts == ["latest.pt", "model_2.pt", "model_3.pt"]
    assert not list(out.rglob("*.tmp*"))
    assert read_checkpoint(out / "checkpoints" / "latest.pt", "fallrec-train")["iteration"] == 3
    scalars = tb_scalars(out)
    for tag in (
        "Loss/surrogate",
        "Loss/value",
        "Loss/balance",
        "Loss/diversity",
        "Loss/l2c2_policy",
        "Loss/l2c2_value",
        "Loss/height_mse",
        "Loss/learning_rate",
        "Gate/expert_5",
        "Estimator/rmse_cm",
        "Perf/samples_per_s",
        "Curriculum/fake_level",
        "Episode_Reward/fake_term",
    ):
        assert tag in scalars, tag
        assert [s for s, _ in scalars[tag]] == [1, 2, 3]
    for tag in ("Train/mean_reward", "Train/mean_episode_length", "Train/success_rate", "Episode/success"):
        # desynchronized starts (random_initial_episode_time): some episodes already end in iteration 1
        assert [s for s, _ in scalars[tag]] == [1, 2, 3], tag
    policy = load_policy(out / "policy.pt")
    assert policy.metadata["joint_names"][0] == "left_hip_yaw" and len(policy.metadata["kp"]) == 10
    assert policy.metadata["n_experts"] == 6 and policy.metadata["preset"] == "cpu"
    assert (out / "policy.onnx").stat().st_size > 0
    assert policy.act(torch.zeros(2, 540)).actions.shape == (2, 10)


def test_every_new_trainer_spreads_episode_times_and_keeps_the_torch_stream(tmp_path):
    """A fresh run, a resume and an --init-from child all start every robot at t = 0 (checkpoints hold no
    physics states), so each spreads its episode clocks once; a second learn() call keeps them going."""
    env_holder = []

    def factory(cfg, n, seed):
        env_holder.append(FakeFallEnv(cfg, n, seed, episode_length=1000))
        return env_holder[-1]

    preset = tiny_preset(save_interval=1)
    steps = preset.algo.num_steps_per_env
    Trainer(preset, tmp_path, 64, 0, env_factory=factory, export_on_finish=False).learn(1)
    first = env_holder[-1].episode_length_buf.clone()
    assert len(set(first.tolist())) > 20, "episode times were not spread over the episode"
    resumed = Trainer(preset, tmp_path, 64, 0, resume=True, env_factory=factory, export_on_finish=False)
    saved_stream = torch.get_rng_state()
    resumed.learn(1)  # nothing left to train: the spread happens, no rollout runs
    assert torch.equal(torch.get_rng_state(), saved_stream), "the spread drew from the resumed torch stream"
    spread = env_holder[-1].episode_length_buf.clone()
    assert len(set(spread.tolist())) > 20 and not torch.equal(spread, first - steps)
    resumed.learn(2)
    assert torch.equal(env_holder[-1].episode_length_buf, spread + steps), "a second learn() re-spread the clocks"


def test_real_env_run_logs_unassisted_success_and_resumes_the_env_state(tmp_path):
    """On the real env: the probe slice's success reaches TensorBoard and the progress line, and a resume
    continues the env's random stream, curricula and schedule from the checkpoint (not from a fresh env)."""
    from conftest import small_env_cfg

    from fallrec.training.sim.env import FallRecoveryEnv

    def real_env(cfg, num_envs, seed):
        cfg.resets.bank_size_per_posture = small_env_cfg().resets.bank_size_per_posture
        cfg.episode_s = 0.3  # episodes end inside every iteration
        return FallRecoveryEnv(cfg, num_envs=num_envs, seed=seed)

    preset = tiny_preset(save_interval=2)
    first = Trainer(preset, tmp_path, 16, 0, env_factory=real_env, export_on_finish=False)
    first.learn(2)
    line = first._log({}, IterationTimes(1.0, 1.0, 2.0), 1)
    assert "unassisted" in line and first.stats.unassisted_success_rate is not None
    assert "(collect 1.00s + learn 1.00s)" in line  # the progress line names how the rollout was collected
    assert "beside learn" in first._log({}, IterationTimes(1.0, 1.0, 1.2, overlapped=True), 1)
    assert "collected beside the last one" in first._log({}, IterationTimes(0.0, 1.0, 1.0, rollout_ready=True), 1)
    saved = first.env.state_dict()
    assert saved["schedule_iteration"] == 1
    first.close()
    resumed = Trainer(preset, tmp_path, 16, 0, resume=True, env_factory=real_env, export_on_finish=False)
    state = resumed.env.state_dict()
    assert state["rng"] == saved["rng"] and state["schedule_iteration"] == 1
    np.testing.assert_array_equal(state["posture_mean_height"], saved["posture_mean_height"])
    resumed.learn(3)
    assert "Train/unassisted_success" in tb_scalars(tmp_path)
    resumed.close()


def test_progress_line_prints_its_brackets_as_text(tmp_path):
    """The MLP ablation has no gate: its progress line says 'gate [n/a]', which rich would read as a markup tag."""
    from rich.console import Console

    preset = tiny_preset()
    preset.policy.kind = "mlp"
    console = Console(record=True, width=400)
    Trainer(preset, tmp_path, 8, 0, env_factory=fake_env_factory, console=console, export_on_finish=False).learn(
        1, progress=False)
    assert "gate [n/a]" in console.export_text()


def test_refuses_to_overwrite_a_run_without_resume(tmp_path):
    Trainer(tiny_preset(), tmp_path, 8, 0, env_factory=fake_env_factory, export_on_finish=False).learn(2)
    with pytest.raises(FileExistsError, match="--resume"):
        Trainer(tiny_preset(), tmp_path, 8, 0, env_factory=fake_env_factory)


def test_resume_restores_state_and_continues(tmp_path):
    first = Trainer(tiny_preset(save_interval=2), tmp_path, 16, 0, env_factory=fake_env_factory, export_on_finish=False)
    first.learn(2)
    saved = {k: v.clone() for k, v in first.alg.actor.state_dict().items()}
    saved_lr = first.alg.learning_rate
    resumed = Trainer(
        tiny_preset(save_interval=2), tmp_path, 16, 0, resume=True, env_factory=fake_env_factory, export_on_finish=False
    )
    assert resumed.iteration == 2 and resumed.alg.learning_rate == saved_lr
    for k, v in resumed.alg.actor.state_dict().items():
        torch.testing.assert_close(v, saved[k], msg=k)
    assert resumed.alg.optimizer.state_dict()["state"], "optimizer moments were not restored"
    resumed.learn(4)
    assert read_checkpoint(tmp_path / "checkpoints" / "latest.pt", "fallrec-train")["iteration"] == 4
    assert [s for s, _ in tb_scalars(tmp_path)["Loss/value"]] == [1, 2, 3, 4]


def test_resume_rejects_mismatched_and_corrupt_checkpoints(tmp_path):
    Trainer(tiny_preset(), tmp_path, 8, 0, env_factory=fake_env_factory, export_on_finish=False).learn(2)
    other = tiny_preset()
    other.policy.num_experts = 4
    with pytest.raises(CheckpointError, match="num_experts: run has 6, now 4"):
        Trainer(other, tmp_path, 8, 0, resume=True, env_factory=fake_env_factory)
    with pytest.raises(CheckpointError, match="num_envs: run has 8, now 16"):
        Trainer(tiny_preset(), tmp_path, 16, 0, resume=True, env_factory=fake_env_factory)
    latest = tmp_path / "checkpoints" / "latest.pt"
    latest.write_bytes(latest.read_bytes()[:1000])
    with pytest.raises(CheckpointError, match="corrupt or truncated"):
        Trainer(tiny_preset(), tmp_path, 8, 0, resume=True, env_factory=fake_env_factory)


def test_init_from_continues_a_parent_checkpoint_under_a_stage(tmp_path):
    parent_dir, child_dir = tmp_path / "parent", tmp_path / "child"
    parent = Trainer(tiny_preset(), parent_dir, 16, 3, env_factory=fake_env_factory, export_on_finish=False)
    parent.learn(2)
    weights = {k: v.clone() for k, v in parent.alg.actor.state_dict().items()}
    ckpt = parent_dir / "checkpoints" / "model_2.pt"
    args = build_parser().parse_args(["--init-from", str(ckpt), "--stage", "polish", "--out", str(child_dir)])
    preset, num_envs, seed = resolve_run_args(args)
    assert (preset.name, num_envs, seed) == ("cpu+polish", 16, 3)
    assert preset.policy == parent.preset.policy  # the parent's networks (from the checkpoint's run settings)
    assert preset.algo.desired_kl == STAGES["polish"][1]["algo.desired_kl"]
    assert preset.env_overrides["termination.fall_penalty"] == 10.0
    child = Trainer(preset, child_dir, num_envs, seed, env_factory=fake_env_factory, export_on_finish=False,
                    init_from=ckpt)
    assert child.iteration == 2 and child.total_samples == parent.total_samples
    assert child.alg.learning_rate == parent.alg.learning_rate
    for k, v in child.alg.actor.state_dict().items():
        torch.testing.assert_close(v, weights[k], msg=k)
    assert child.alg.optimizer.state_dict()["state"], "optimizer moments were not carried over"
    assert child.env_cfg.termination.fall_penalty == 10.0
    child.learn(4)
    config = json.loads((child_dir / "config.json").read_text())
    assert config["init_from"]["iteration"] == 2 and config["init_from"]["preset"] == "cpu"
    assert len(config["init_from"]["sha256"]) == 64
    # The child is an ordinary run from here: --resume continues it and keeps its provenance.
    args = build_parser().parse_args(["--resume", "--out", str(child_dir)])
    preset, num_envs, seed = resolve_run_args(args)
    resumed = Trainer(preset, child_dir, num_envs, seed, resume=True, env_factory=fake_env_factory,
                      export_on_finish=False)
    assert resumed.iteration == 4 and resumed.preset.name == "cpu+polish"
    resumed.learn(6)
    assert json.loads((child_dir / "config.json").read_text())["init_from"] == config["init_from"]


def test_init_from_and_stage_reject_bad_input(tmp_path):
    Trainer(tiny_preset(), tmp_path / "p", 8, 0, env_factory=fake_env_factory, export_on_finish=False).learn(2)
    ckpt = str(tmp_path / "p" / "checkpoints" / "latest.pt")
    out = ["--out", str(tmp_path / "c")]
    with pytest.raises(ValueError, match="--stage continues a trained run"):
        resolve_run_args(build_parser().parse_args(["--stage", "polish", *out]))
    with pytest.raises(ValueError, match="unknown stage 'bogus'; valid stages: polish"):
        resolve_run_args(build_parser().parse_args(["--init-from", ckpt, "--stage", "bogus", *out]))
    with pytest.raises(ValueError, match="unknown stage 'bogus'"):
        resolve_run_args(build_parser().parse_args(["--init-from", ckpt, "--stage", "polish,bogus", *out]))
    with pytest.raises(ValueError, match="only --resume"):
        resolve_run_args(build_parser().parse_args(["--init-from", ckpt, "--resume", *out]))
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        resolve_run_args(build_parser().parse_args(["--init-from", str(tmp_path / "nope.pt"), *out]))
    other = tiny_preset()
    other.policy.num_experts = 4  # other networks than the parent's: named, nothing written
    with pytest.raises(CheckpointError, match="actor"):
        Trainer(other, tmp_path / "c", 8, 0, env_factory=fake_env_factory, init_from=ckpt)
    assert not (tmp_path / "c" / "checkpoints" / "latest.pt").exists()


def test_iterations_below_the_start_are_refused_before_anything_is_written(tmp_path, capsys):
    run = tmp_path / "p"
    Trainer(tiny_preset(), run, 8, 0, env_factory=fake_env_factory, export_on_finish=False).learn(3)
    ckpt = str(run / "checkpoints" / "latest.pt")
    # A stage run counts on from its parent's iteration: --iterations 2 from iteration 3 would train nothing.
    assert main(["--init-from", ckpt, "--stage", "polish", "--iterations", "2", "--out", str(tmp_path / "c")]) == 2
    said = capsys.readouterr().out
    assert "is not beyond" in said and "--iterations 5" in said
    assert not (tmp_path / "c").exists()
    assert main(["--init-from", ckpt, "--iterations", "3", "--out", str(tmp_path / "c")]) == 2
    assert main(["--resume", "--iterations", "2", "--out", str(run)]) == 2
    assert "is below" in capsys.readouterr().out
    assert read_checkpoint(run / "checkpoints" / "latest.pt", "fallrec-train")["iteration"] == 3


def test_export_of_a_checkpoint_matches_the_runs_own_export(tmp_path):
    run = tmp_path / "run"
    Trainer(tiny_preset(), run, 8, 0, env_factory=fake_env_factory).learn(2)  # exports policy.pt on finish
    path = export_checkpoint(run / "checkpoints" / "model_2.pt", tmp_path / "exported", env_factory=fake_env_factory)
    own, exported = load_policy(run / "policy.pt"), load_policy(path)
    assert exported.metadata == own.metadata and exported.metadata["iteration"] == 2
    obs = torch.randn(5, 540)
    torch.testing.assert_close(exported.act(obs).actions, own.act(obs).actions, rtol=0, atol=0)
    assert path.with_suffix(".onnx").stat().st_size > 0
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    assert main(["--export", str(bad), "--out", str(tmp_path / "x")]) == 2
    assert not (tmp_path / "x").exists()


def test_average_of_checkpoints_is_their_parameter_mean_and_exports(tmp_path):
    run = tmp_path / "run"
    Trainer(tiny_preset(save_interval=1), run, 8, 0, env_factory=fake_env_factory, export_on_finish=False).learn(3)
    sources = [run / "checkpoints" / f"model_{i}.pt" for i in (3, 1, 2)]  # any order: sorted by iteration
    out = tmp_path / "avg" / "mean.pt"
    assert main(["--average", *map(str, sources), "--out", str(out)]) == 0
    avg = read_checkpoint(out, "fallrec-train")
    states = [read_checkpoint(p, "fallrec-train") for p in sorted(sources)]
    assert [s["iteration"] for s in avg["averaged_from"]] == [1, 2, 3]
    assert avg["iteration"] == 3 and avg["total_samples"] == states[-1]["total_samples"]
    moments = [group["exp_avg"] for group in avg["alg"]["optimizer_state_dict"]["state"].values()]
    newest = [group["exp_avg"] for group in states[-1]["alg"]["optimizer_state_dict"]["state"].values()]
    assert all(torch.equal(a, b) for a, b in zip(moments, newest, strict=True))  # the newest one's optimizer
    for net in ("actor_state_dict", "critic_state_dict"):
        got = avg["alg"][net]
        for key, value in got.items():
            if key.endswith("._std"):  # recomputed from the averaged variance, not averaged itself
                torch.testing.assert_close(value, got[key.removesuffix("_std") + "_var"].sqrt())
            elif value.is_floating_point():
                mean = torch.stack([s["alg"][net][key] for s in states]).mean(0)
                torch.testing.assert_close(value, mean, rtol=1e-6, atol=1e-7)
            else:  # sample counts: the newest
                assert torch.equal(value, states[-1]["alg"][net][key])
    some = "mlp.gate.0.weight"
    assert not torch.equal(avg["alg"]["actor_state_dict"][some], states[-1]["alg"]["actor_state_dict"][some])
    policy = load_policy(export_checkpoint(out, tmp_path / "exported", env_factory=fake_env_factory))
    assert policy.metadata["averaged_from"] == [1, 2, 3] and policy.metadata["iteration"] == 3
    from fallrec.training.eval.rollout import load_controllers

    assert load_controllers([str(out)])[0].name == "cpu@avg1-3x3"  # fallrec-eval's row for it


def test_average_refuses_mismatched_or_bad_checkpoints(tmp_path, capsys):
    run, other = tmp_path / "run", tmp_path / "other"
    Trainer(tiny_preset(save_interval=1), run, 8, 0, env_factory=fake_env_factory, export_on_finish=False).learn(2)
    wide = tiny_preset(save_interval=1)
    wide.policy.expert_hidden = (48, 16, 16)
    Trainer(wide, other, 8, 0, env_factory=fake_env_factory, export_on_finish=False).learn(1)
    m1, m2 = (str(run / "checkpoints" / f"model_{i}.pt") for i in (1, 2))
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"truncated")
    out = tmp_path / "avg.pt"
    cases = [([m1], "at least two"), ([m1, m2, str(other / "checkpoints" / "model_1.pt")], "configured differently"),
             ([m1, m1], "the same iteration twice"), ([m1, str(bad)], "corrupt"),
             ([m1, str(tmp_path / "missing.pt")], "no such checkpoint"),
             ([m1, str(export_checkpoint(m2, tmp_path / "exp", env_factory=fake_env_factory))], "'fallrec-policy'")]
    for paths, message in cases:
        assert main(["--average", *paths, "--out", str(out)]) == 2
        assert message in " ".join(capsys.readouterr().out.split())  # rich wraps long lines
        assert not out.exists()
    assert main(["--average", m1, m2, "--out", str(tmp_path / "avg")]) == 2  # a file name, not a folder
    assert ".pt" in capsys.readouterr().out
    assert main(["--average", m1, m2, "--export", m1, "--out", str(out)]) == 2
    assert "separate commands" in capsys.readouterr().out


KILL_SCRIPT = textwrap.dedent("""
    import sys, time, torch
    sys.path.insert(0, {tests!r})
    import test_train, fake_env
    from fallrec.training.rl.trainer import Trainer

    class SlowEnv(fake_env.FakeFallEnv):
        def step(self, actions):
            time.sleep(0.01)  # slow enough that the kill lands mid-iteration
            return super().step(actions)

    torch.set_num_threads(1)
    resume = len(sys.argv) > 2
    Trainer(test_train.tiny_preset(save_interval=3), sys.argv[1], 8, 0, resume=resume,
            env_factory=lambda cfg, n, seed: SlowEnv(cfg, n, seed)).learn(int(sys.argv[2]) if resume else 1000)
""")


def test_resume_after_sigkill_loses_at_most_k_iterations(tmp_path):
    script = tmp_path / "run.py"
    script.write_text(KILL_SCRIPT.format(tests=str(TESTS_DIR)))
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [PYTHON, str(script), str(out)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    lines, deadline = [], time.time() + 120
    while time.time() < deadline:
        line = proc.stdout.readline()
        lines.append(line)
        if line.startswith("it ") and int(line.split()[1]) >= 7:
            time.sleep(0.15)  # inside the next iteration's rollout
            break
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    last_done = max(int(x.split()[1]) for x in lines if x.startswith("it "))
    assert last_done >= 7, "".join(lines)
    saved = read_checkpoint(out / "checkpoints" / "latest.pt", "fallrec-train")["iteration"]
    assert last_done - saved <= 3  # K = 3
    resumed = subprocess.run([PYTHON, str(script), str(out), str(saved + 2)], capture_output=True, text=True)
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    first_resumed = int(next(x for x in resumed.stdout.splitlines() if x.startswith("it ")).split()[1])
    assert first_resumed == saved + 1
    assert (out / "policy.pt").is_file()


DIST_SCRIPT = textwrap.dedent("""
    import sys, torch
    sys.path.insert(0, {tests!r})
    import test_train, fake_env
    from fallrec.training.rl.trainer import Distributed, Trainer

    torch.set_num_threads(1)
    d = Distributed.from_env()
    d.init("cpu")
    t = Trainer(test_train.tiny_preset(), sys.argv[1], 8, 0, env_factory=fake_env.fake_env_factory, distributed=d)
    first_obs = float(t.env.get_observations()["policy"].sum())
    t.learn(3)
    print(f"rank {{d.rank}} first_obs {{first_obs:.6f}}", flush=True)
    torch.distributed.destroy_process_group()
""")


def test_two_process_gloo_run_ends_with_identical_parameters(tmp_path):
    script = tmp_path / "dist.py"
    script.write_text(DIST_SCRIPT.format(tests=str(TESTS_DIR)))
    torchrun = Path(PYTHON).with_name("torchrun")
    result = subprocess.run(
        [str(torchrun), "--nproc_per_node=2", "--master_port=29517", str(script), str(tmp_path / "run")],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    digests = json.loads((tmp_path / "run" / "distributed.json").read_text())["rank_digests"]
    assert len(digests) == 2 and digests[0] == digests[1]
    firsts = sorted(line.split()[-1] for line in result.stdout.splitlines() if " first_obs " in line)
    assert len(firsts) == 2 and firsts[0] != firsts[1], "both ranks saw the same env (same seed)"
    assert read_checkpoint(tmp_path / "run" / "checkpoints" / "latest.pt", "fallrec-train")["run"]["world_size"] == 2


def greedy_return(alg, steps: int = 40, n: int = 64) -> float:
    """Mean return of the policy's mean action on fixed starts of the toy task (no exploration noise)."""
    env = FakeFallEnv(None, n, seed=123, episode_length=steps)
    obs, total = env.get_observations(), torch.zeros(n)
    with torch.inference_mode():
        for _ in range(steps):
            obs, reward, _, _ = env.step(alg.actor(obs))
            total += reward
    return total.mean().item()


def test_fake_task_learning_improves_return(tmp_path):
    """The full PPO + MoE + aux + L2C2 stack learns the toy task: the mean action's return on fixed starts rises
    from ~0 (untrained: x stays where it starts) towards the optimum 40 within 60 iterations (measured 20-26 over
    seeds 0-3). Judged without the action noise, so it measures what was learned, not how much noise is left."""
    torch.manual_seed(0)
    preset = tiny_preset(save_interval=100)
    preset.algo.num_steps_per_env = 16
    trainer = Trainer(preset, tmp_path, 32, 0, env_factory=fake_env_factory, export_on_finish=False)
    before = greedy_return(trainer.alg)
    trainer.learn(60)
    after = greedy_return(trainer.alg)
    assert after > before + 10.0, (before, after)


@pytest.mark.slow
def test_real_env_assisted_rising_improves_return_and_success(tmp_path):
    """Easy setting of the real env: robots lying on their back or front, a constant assist force of 0.5 body
    weight at the head (the curriculum frozen), no randomization, pushes or slopes, 3 s episodes. The untrained
    policy stands up in few of these episodes; a short run must raise return and success. Measured with 256 robots,
    training seeds 0-3: success 4-12 % -> 32-50 % after 60 iterations, return 1.7-2.2 -> 3.9-4.8. With 128 robots
    the same run is too noisy to test (seed 0 gave 0.09 -> 0.29 on one machine and 0.09 -> 0.12 on another)."""
    from fallrec.training.sim.env import FallRecoveryEnv

    def easy_env(cfg, num_envs, seed):
        cfg.resets.postures = ("supine", "prone")
        cfg.resets.arbitrary_fraction = cfg.resets.stand_fraction = cfg.resets.crouch_fraction = 0.0
        cfg.resets.bank_size_per_posture = 32
        cfg.probe_fraction = 0.0  # every robot gets the assist, so `returns` and `success` cover the same episodes
        cfg.randomization.enabled = False
        cfg.terrain.slope_fraction = 0.0
        cfg.episode_s = 3.0
        # A stationary reward, so returns early and late are comparable: frozen assist, no other curricula.
        cfg.curriculum.assist_force_init, cfg.curriculum.assist_decay = 0.5, 1.0
        cfg.curriculum.velocity_curriculum = cfg.curriculum.posture_curriculum = False
        cfg.rewards.adaptive_sigma = False
        return FallRecoveryEnv(cfg, num_envs=num_envs, seed=seed)

    preset = get_preset("cpu")
    preset.policy = dataclasses.replace(preset.policy, init_std=0.5)
    preset.save_interval = 1000
    preset.random_initial_episode_time = False
    num_envs = 256
    trainer = Trainer(preset, tmp_path, num_envs, 0, env_factory=easy_env, export_on_finish=False)
    # Episodes start in sync (150 steps = 6.25 iterations), so each round of num_envs finished episodes is full-length:
    # compare the first round with the last one.
    trainer.learn(7)
    early_return = statistics.fmean(list(trainer.stats.returns)[:num_envs])
    early_success = statistics.fmean(list(trainer.stats.success)[:num_envs])
    trainer.learn(int(os.getenv("FALLREC_LEARN_ITERS", "60")))
    late_return = statistics.fmean(list(trainer.stats.returns)[-num_envs:])
    late_success = statistics.fmean(list(trainer.stats.success)[-num_envs:])
    print(f"return {early_return:.2f} -> {late_return:.2f}, success {early_success:.2f} -> {late_success:.2f}")
    assert late_return > early_return + 0.3 * abs(early_return), (early_return, late_return)
    assert late_success > early_success + 0.1, (early_success, late_success)


@pytest.mark.slow
def test_torchrun_cli_on_the_real_env(tmp_path):
    """`torchrun --nproc_per_node=2 -m fallrec.training.rl.train` on the real env: gloo, one env pool per rank."""
    torchrun = Path(PYTHON).with_name("torchrun")
    out = tmp_path / "ddp"
    result = subprocess.run([str(torchrun), "--nproc_per_node=2", "--master_port=29518", "-m",
                             "fallrec.training.rl.train", "--preset", "cpu", "--iterations", "2", "--num-envs", "16",
                             "--out", str(out)], capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    digests = json.loads((out / "distributed.json").read_text())["rank_digests"]
    assert len(digests) == 2 and digests[0] == digests[1]
    assert load_policy(out / "policy.pt").metadata["preset"] == "cpu"


def test_stages_stack_on_a_staged_parent(tmp_path):
    from fallrec.training.rl.presets import staged_preset

    preset = staged_preset(staged_preset(get_preset("cpu"), "polish"), "stuck-replay")
    assert preset.name == "cpu+polish+stuck-replay"
    env_cfg = env_cfg_from_overrides(preset.env_overrides)
    assert env_cfg.stuck_replay.fraction == 0.5 and env_cfg.termination.fall_penalty == 10.0
    assert preset.algo.entropy_coef == STAGES["polish"][1]["algo.entropy_coef"]
    # --stage A,B applies them in that order, as a recipe phase does
    Trainer(tiny_preset(), tmp_path / "p", 8, 0, env_factory=fake_env_factory, export_on_finish=False).learn(1)
    args = build_parser().parse_args(["--init-from", str(tmp_path / "p" / "checkpoints" / "latest.pt"),
                                      "--stage", "polish,quiet", "--out", str(tmp_path / "c")])
    stacked = resolve_run_args(args)[0]
    assert stacked.name.endswith("+polish+quiet")
    assert stacked.algo.entropy_coef == STAGES["polish"][1]["algo.entropy_coef"]
    assert tuple(stacked.policy.std_range) == tuple(STAGES["quiet"][1]["policy.std_range"])


@pytest.mark.parametrize("stage", sorted(STAGES))
def test_every_stage_builds_a_valid_env_config(stage):
    from fallrec.training.rl.presets import staged_preset

    preset = staged_preset(get_preset("cpu"), stage)
    env_cfg = env_cfg_from_overrides(json.loads(json.dumps(preset.env_overrides)))  # as config.json holds them
    env_cfg.validate()
    for path, value in STAGES[stage][1].items():
        if path.startswith("env."):
            target = env_cfg
            *parents, leaf = path.removeprefix("env.").split(".")
            for part in parents:
                target = getattr(target, part)
            assert list(np.atleast_1d(getattr(target, leaf))) == list(np.atleast_1d(value)), path


def _child_of_a_tiny_parent(tmp_path, *args: str) -> tuple[Trainer, Trainer]:
    """A 2-iteration parent run and a child started from its latest checkpoint with `fallrec-train` arguments."""
    parent = Trainer(tiny_preset(), tmp_path / "p", 8, 0, env_factory=fake_env_factory, export_on_finish=False)
    parent.learn(2)
    ckpt = tmp_path / "p" / "checkpoints" / "latest.pt"
    cli = build_parser().parse_args(["--init-from", str(ckpt), *args, "--out", str(tmp_path / "c")])
    preset, num_envs, seed = resolve_run_args(cli)
    child = Trainer(preset, tmp_path / "c", num_envs, seed, env_factory=fake_env_factory, export_on_finish=False,
                    init_from=ckpt)
    return parent, child


def test_init_from_may_change_the_number_of_envs(tmp_path):
    parent, child = _child_of_a_tiny_parent(tmp_path, "--num-envs", "16")
    preset = child.preset
    assert (preset.name, child.num_envs) == (parent.preset.name, 16)  # no --stage: the parent's preset as it was
    child.learn(4)  # twice the batch per iteration from the same weights
    assert child.total_samples == parent.total_samples + 2 * 16 * preset.algo.num_steps_per_env
    assert json.loads((tmp_path / "c" / "config.json").read_text())["run"]["num_envs"] == 16


def test_a_stage_with_a_fixed_learning_rate_starts_at_it_and_keeps_it(tmp_path):
    parent, child = _child_of_a_tiny_parent(tmp_path, "--stage", "anneal")
    algo = child.preset.algo
    assert algo.schedule == "fixed" and algo.learning_rate == 1e-4 != parent.alg.learning_rate
    assert child.alg.learning_rate == 1e-4  # not the parent's last adaptive rate
    assert all(g["lr"] == 1e-4 for g in child.alg.optimizer.param_groups)
    assert child.alg.optimizer.state_dict()["state"], "the optimizer moments still come from the parent"
    child.learn(4)
    assert child.alg.learning_rate == 1e-4


def test_a_critic_warm_up_keeps_the_actor_for_its_iterations_then_trains_it(tmp_path):
    preset = tiny_preset()
    preset.algo.actor_warmup_iterations = 2
    trainer = Trainer(preset, tmp_path, 8, 0, env_factory=fake_env_factory, export_on_finish=False)
    start = [p.detach().clone() for p in trainer.alg.actor.policy_parameters()]
    critic = [p.detach().clone() for p in trainer.alg.critic.parameters()]
    trainer.learn(2)
    assert all(torch.equal(p, w) for p, w in zip(trainer.alg.actor.policy_parameters(), start, strict=True))
    assert any(not torch.equal(p, w) for p, w in zip(trainer.alg.critic.parameters(), critic, strict=True))
    trainer.learn(3)
    assert any(not torch.equal(p, w) for p, w in zip(trainer.alg.actor.policy_parameters(), start, strict=True))


def test_saved_preset_fills_in_later_fields_and_names_a_checkpoint_without_run_settings():
    run = {"preset": preset_to_dict(get_preset("cpu"))}
    del run["preset"]["algo"]["actor_warmup_iterations"]  # a run saved before the field existed
    assert saved_preset(run, "old.pt").algo.actor_warmup_iterations == 0
    for missing in ({}, None, {"num_envs": 8}):
        with pytest.raises(CheckpointError, match="x.pt: no run settings"):
            saved_preset(missing, "x.pt")
