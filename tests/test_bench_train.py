"""Issue 9: the single-pass L2C2 update equals the two-pass one, its subset variant is unbiased, the compile
fallback, and `fallrec-bench-train` (collection-only vs end-to-end samples/s) on tiny sizes."""

from __future__ import annotations

import re
import sys

import pytest
import torch
from fake_env import fake_env_factory
from ppo_reference import filled_ppo, reference_losses
from rsl_rl.storage import RolloutStorage

from fallrec.training.rl import bench_train
from fallrec.training.rl.ppo import ModelInputs, MoEPPO
from fallrec.training.rl.presets import apply_overrides, get_preset, parse_override, preset_identity, with_added_fields
from fallrec.training.rl.trainer import Trainer


def loss_and_grads(alg: MoEPPO, fn) -> tuple[torch.Tensor, dict, list[torch.Tensor]]:
    lr = alg.learning_rate  # the adaptive-KL rule inside the loss moves it; every call starts from the same one
    params = [*alg.actor.parameters(), *alg.critic.parameters()]
    for p in params:
        p.grad = None
    loss, terms = fn()[:2]
    loss.backward()
    alg.learning_rate = lr
    return loss.detach(), {k: v.detach() for k, v in terms.items()}, [
        p.grad.clone() if p.grad is not None else torch.zeros_like(p) for p in params
    ]


def test_single_pass_l2c2_equals_the_two_pass_update_on_a_fixed_batch():
    alg = filled_ppo()
    batch, inputs = next(alg._mini_batches())
    b = inputs.actor.shape[0]
    assert inputs.next_actor.shape[0] == b  # l2c2_fraction 1: every row
    obs = alg.storage.observations.flatten(0, 1)
    u = torch.rand(b)
    new_loss, new_terms, new_grads = loss_and_grads(alg, lambda: alg._losses(batch, inputs, u=u))
    ref_loss, ref_terms, ref_grads = loss_and_grads(
        alg, lambda: reference_losses(alg, batch, obs[inputs.rows], obs[inputs.next_rows], inputs.next_valid, u))
    assert new_terms.keys() == ref_terms.keys()
    assert 0 < int(inputs.next_valid.sum()) < b
    assert float(ref_terms["l2c2_policy"]) > 1e-4 and float(ref_terms["kl"]) > 1e-4  # nothing trivially zero
    assert abs(float(new_loss) - float(ref_loss)) < 1e-5
    for key in ref_terms:
        assert abs(float(new_terms[key]) - float(ref_terms[key])) < 1e-5, key
        assert float(new_terms[key]) == pytest.approx(float(ref_terms[key]), rel=1e-5, abs=1e-7), key
    for new, ref in zip(new_grads, ref_grads, strict=True):
        torch.testing.assert_close(new, ref, rtol=1e-4, atol=1e-6)


def _reordered(batch, inputs: ModelInputs, full_next: tuple, perm: torch.Tensor, m: int):
    """The same mini-batch with its rows in order `perm`, L2C2 on the first m of them."""
    take = lambda t: t[perm] if t is not None else None  # noqa: E731
    new_batch = RolloutStorage.Batch(
        actions=take(batch.actions), values=take(batch.values), advantages=take(batch.advantages),
        returns=take(batch.returns), old_actions_log_prob=take(batch.old_actions_log_prob),
        old_distribution_params=tuple(take(p) for p in batch.old_distribution_params))
    new_inputs = ModelInputs(
        rows=take(inputs.rows), actor=take(inputs.actor), critic=take(inputs.critic), upright=take(inputs.upright),
        height=take(inputs.height), next_rows=take(inputs.next_rows), next_valid=take(inputs.next_valid),
        next_actor=full_next[0][perm][:m], next_critic=full_next[1][perm][:m])
    return new_batch, new_inputs


def test_l2c2_on_a_subset_is_the_full_batch_l2c2_in_expectation():
    """Over the two halves of a mini-batch (each a possible random subset at fraction 0.5), the subset estimates of
    loss, L2C2 terms and gradient average to the full-batch ones exactly, so a uniformly random subset is unbiased."""
    alg = filled_ppo()
    batch, inputs = next(alg._mini_batches())
    b = inputs.actor.shape[0]
    m = b // 2
    u = torch.rand(b)
    full_next = (inputs.next_actor, inputs.next_critic)
    full = loss_and_grads(alg, lambda: alg._losses(batch, inputs, u=u))
    halves = []
    for perm in (torch.arange(b), torch.arange(b).roll(m)):
        sub_batch, sub_inputs = _reordered(batch, inputs, full_next, perm, m)
        halves.append(loss_and_grads(alg, lambda sb=sub_batch, si=sub_inputs, p=perm: alg._losses(sb, si, u=u[p][:m])))
    for key in ("l2c2_policy", "l2c2_value"):
        assert float(halves[0][1][key]) != pytest.approx(float(full[1][key]), rel=1e-3)  # each half alone differs
        mean = (float(halves[0][1][key]) + float(halves[1][1][key])) / 2
        assert mean == pytest.approx(float(full[1][key]), rel=1e-5, abs=1e-7), key
    assert (float(halves[0][0]) + float(halves[1][0])) / 2 == pytest.approx(float(full[0]), rel=1e-5)
    for g_full, g_a, g_b in zip(full[2], halves[0][2], halves[1][2], strict=True):
        torch.testing.assert_close((g_a + g_b) / 2, g_full, rtol=1e-4, atol=1e-6)


def test_l2c2_fraction_takes_the_first_rows_and_their_next_states():
    alg = filled_ppo(l2c2_fraction=0.25)
    obs = alg.storage.observations.flatten(0, 1)
    with torch.no_grad():
        actor_in, critic_in = alg.actor.get_latent(obs), alg.critic.get_latent(obs)
    count = 0
    for _, inputs in alg._mini_batches():
        b = inputs.rows.shape[0]
        assert inputs.next_actor.shape[0] == inputs.next_critic.shape[0] == round(0.25 * b)
        m = inputs.next_actor.shape[0]
        assert torch.equal(inputs.actor, actor_in[inputs.rows]) and torch.equal(inputs.critic, critic_in[inputs.rows])
        assert torch.equal(inputs.next_actor, actor_in[inputs.next_rows[:m]])
        assert torch.equal(inputs.next_critic, critic_in[inputs.next_rows[:m]])
        assert torch.equal(inputs.upright, -obs["policy"][inputs.rows, -1])
        count += 1
    assert count == alg.num_learning_epochs * alg.num_mini_batches
    losses = alg.update()
    assert losses["l2c2_policy"] > 0 and losses["l2c2_value"] > 0
    with pytest.raises(ValueError, match="l2c2_fraction"):
        filled_ppo(num_envs=4, steps=2, l2c2_fraction=0.0)


def test_a_failing_compile_falls_back_to_the_eager_update(monkeypatch):
    def broken_compile(fn, *args, **kwargs):
        def run(*a, **k):
            raise RuntimeError("no C++ compiler")
        return run

    monkeypatch.setattr(torch, "compile", broken_compile)
    alg = filled_ppo(num_envs=8, steps=4, torch_compile=True)
    with pytest.warns(UserWarning, match="torch.compile failed"):
        losses = alg.update()
    assert alg._networks_fn == alg._networks and losses["l2c2_policy"] > 0


def test_speed_knobs_are_not_part_of_a_runs_identity_and_older_configs_read_as_they_ran():
    preset = get_preset("cpu")
    identity = preset_identity(preset)
    assert "torch_compile" not in identity["algo"]
    assert "l2c2_fraction" in identity["algo"] and "overlap_collection" in identity["algo"]  # they change learning
    added = ("l2c2_fraction", "overlap_collection")
    old = {"preset": {"algo": {k: v for k, v in identity["algo"].items() if k not in added}}}
    algo = with_added_fields(old)["preset"]["algo"]
    assert algo["l2c2_fraction"] == 1.0 and algo["overlap_collection"] is False  # how runs before them trained
    # paper: Table II as written; cpu: half-batch L2C2 with overlapped collection (docs/training.md)
    assert get_preset("paper").algo.l2c2_fraction == 1.0 and not get_preset("paper").algo.overlap_collection
    assert get_preset("cpu").algo.l2c2_fraction == 0.5 and get_preset("cpu").algo.overlap_collection


def test_compile_is_opt_in_everywhere():
    """Eager by default (an 8-expert update compiled was 5x slower on 2 cores); --compile opts in."""
    from fallrec.training.rl import bench_train, table3
    from fallrec.training.rl.train import build_parser

    assert build_parser().parse_args(["--out", "x"]).compile is False
    assert build_parser().parse_args(["--out", "x", "--compile"]).compile is True
    assert bench_train.build_parser().parse_args([]).compile is False
    assert table3.build_parser().parse_args(["--budget-samples", "1M"]).compile is False
    assert table3.Table3Cfg(budget_samples=1).torch_compile is False
    assert get_preset("cpu").algo.torch_compile is False  # the library default: Trainer users opt in


# ---------------------------------------------------------------------------------------------- the benchmark


def _check_consistent(r: dict) -> None:
    samples = r["samples_per_iteration"]
    assert samples == r["num_envs"] * r["steps_per_env"]
    assert r["collect_only_samples_per_s"] == pytest.approx(samples / r["collect_only_s"])
    assert r["e2e_iteration_s"] == pytest.approx(r["e2e_collect_s"] + r["e2e_learn_s"])
    assert r["e2e_samples_per_s"] == pytest.approx(samples / r["e2e_iteration_s"])
    assert r["sequential_ratio"] == pytest.approx(r["e2e_samples_per_s"] / r["collect_only_samples_per_s"])
    if r["overlap_collection"]:
        assert r["overlap_samples_per_s"] == pytest.approx(samples / r["overlap_iteration_s"])
        assert r["ratio"] == r["overlap_ratio"] == pytest.approx(r["collect_only_s"] / r["overlap_iteration_s"])
        assert len(r["per_round"][0]) == 4 and r["overlap_collect_s"] > 0 and r["overlap_learn_s"] > 0
    else:
        assert r["ratio"] == r["sequential_ratio"] and len(r["per_round"][0]) == 3
    assert r["learn_fraction"] == pytest.approx(r["e2e_learn_s"] / r["e2e_iteration_s"])
    assert r["cpu_ratio"] == pytest.approx(r["collect_only_cpu_s"] / (r["e2e_collect_cpu_s"] + r["e2e_learn_cpu_s"]))
    assert len(r["per_round"]) == len(r["per_round_cpu"]) == r["rounds"]
    assert r["collect_only_s"] == pytest.approx(sum(t[0] for t in r["per_round"]) / r["rounds"])
    assert r["ratio"] > 0 and 0 < r["learn_fraction"] < 1  # tiny sizes: ms timings, no bounds beyond that


def test_measure_on_the_fake_env_returns_consistent_fields():
    preset = get_preset("cpu")
    preset.policy.expert_hidden, preset.critic_hidden = (16, 16, 16), (16,)
    preset.algo.num_steps_per_env = 4
    r = bench_train.measure(preset, num_envs=8, rounds=2, warmup=1, env_factory=fake_env_factory)
    _check_consistent(r)
    assert r["num_envs"] == 8 and r["steps_per_env"] == 4 and r["rounds"] == 2 and r["overlap_collection"]
    preset.algo.overlap_collection = False
    sequential = bench_train.measure(preset, num_envs=8, rounds=1, warmup=1, env_factory=fake_env_factory)
    _check_consistent(sequential)
    assert not sequential["overlap_collection"] and "overlap_ratio" not in sequential


def test_cli_on_the_real_env_prints_one_consistent_report(capsys):
    code = bench_train.main(["--num-envs", "4", "--rounds", "1", "--warmup", "1", "--threads", "1", "--no-compile",
                             "--set", "algo.num_steps_per_env=2", "--json"])
    assert code == 0
    out = capsys.readouterr().out
    for label in ("collection only", "sequential", "overlapped", "ratio e2e/collect", "learn / collect"):
        assert label in out, out
    import json

    r = json.loads(out[out.index("{"):])
    _check_consistent(r)
    assert r["preset"] == "cpu" and r["num_envs"] == 4 and r["steps_per_env"] == 2
    printed = float(re.search(r"ratio e2e/collect\s*:\s*([0-9.]+)", out).group(1))
    assert printed == pytest.approx(r["ratio"], abs=5e-3)


def test_bench_train_is_registered_as_a_console_script():
    from pathlib import Path

    text = (Path(__file__).resolve().parent.parent / "pyproject.toml").read_text()
    assert 'fallrec-bench-train = "fallrec.training.rl.bench_train:main"' in text
    assert sys.modules["fallrec.training.rl.bench_train"].main is bench_train.main
    assert Trainer is bench_train.Trainer  # the benchmark drives fallrec-train's own Trainer


def test_set_takes_bools_as_written_and_rejects_a_value_of_the_wrong_type(capsys):
    assert parse_override("algo.bf16_autocast=true") == ("algo.bf16_autocast", True)
    assert parse_override("algo.use_l2c2=False") == ("algo.use_l2c2", False)
    preset = get_preset("cpu")
    apply_overrides(preset, {"algo.learning_rate": 1, "algo.bf16_autocast": True})
    assert preset.algo.learning_rate == 1.0 and isinstance(preset.algo.learning_rate, float)
    assert preset.algo.bf16_autocast is True
    for bad in ({"algo.bf16_autocast": "yes"}, {"algo.num_mini_batches": 2.5}, {"algo.learning_rate": "fast"}):
        with pytest.raises(ValueError, match="algo."):
            apply_overrides(get_preset("cpu"), bad)
    assert bench_train.main(["--set", "algo.bf16_autocast=yes"]) == 2
    assert "algo.bf16_autocast is a bool" in capsys.readouterr().err
