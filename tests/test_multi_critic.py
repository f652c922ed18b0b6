"""Multi-critic PPO (critics.py, HoST): per-group critics, returns, GAE and normalized advantages summed with the
group weights; one group is today's update; overlapped collection, checkpoints and resume with groups."""

from __future__ import annotations

import pytest
import torch
from fake_env import fake_env_factory
from ppo_reference import filled_ppo
from rich.console import Console

from fallrec.training.rl.critics import GroupCritics, group_advantages
from fallrec.training.rl.presets import get_preset
from fallrec.training.rl.trainer import Trainer, parameter_digest
from fallrec.training.sim.host_rewards import HOST_GROUPS

THREE = {"reward_groups": ("a", "b", "c"), "reward_group_weights": (2.5, 0.1, 1.0)}


def _state(alg) -> dict[str, torch.Tensor]:
    return {**{f"actor.{k}": v for k, v in alg.actor.state_dict().items()},
            **{f"critic.{k}": v for k, v in alg.critic.state_dict().items()}}


def test_one_group_is_todays_update():
    """One group of weight 1 learns exactly what the single critic does: same returns, advantages, losses and
    parameters after an update from the same seed."""
    plain, grouped = filled_ppo(), filled_ppo(reward_groups=("all",), reward_group_weights=(1.0,))
    assert grouped.group_weights is not None and plain.group_weights is None
    for name in ("rewards", "values", "returns", "advantages"):
        assert torch.equal(getattr(plain.storage, name), getattr(grouped.storage, name)), name
    torch.manual_seed(1)
    plain_losses = plain.update()
    torch.manual_seed(1)
    grouped_losses = grouped.update()
    assert grouped_losses.pop("value_all") >= 0 and grouped_losses == plain_losses
    assert plain.learning_rate == grouped.learning_rate
    for key, value in _state(plain).items():
        assert torch.equal(_state(grouped)[key], value), key


def _gae(rewards, values, dones, last, gamma, lam):
    """GAE of one reward stream (T, N), written out."""
    adv, out = torch.zeros_like(last), torch.zeros_like(rewards)
    for t in reversed(range(rewards.shape[0])):
        nxt = last if t == rewards.shape[0] - 1 else values[t + 1]
        keep = 1.0 - dones[t]
        delta = rewards[t] + keep * gamma * nxt - values[t]
        adv = delta + keep * gamma * lam * adv
        out[t] = adv + values[t]
    return out


def test_each_group_has_its_critic_returns_and_normalized_advantage():
    alg = filled_ppo(**THREE)
    st = alg.storage
    assert isinstance(alg.critic.mlp, GroupCritics) and len(alg.critic.mlp.critics) == 3
    assert st.rewards.shape == st.values.shape == st.returns.shape == (8, 32, 3) and st.advantages.shape == (8, 32, 1)
    # returns: every group's own GAE. The critics' values of the last observation are not stored; the last step's
    # return gives them (R_T-1 = r_T-1 + gamma V_T, V_T unused where that step ended an episode).
    dones = st.dones.float().squeeze(-1)
    for g in range(3):
        r, v = st.rewards[..., g], st.values[..., g]
        last = (st.returns[-1, :, g] - r[-1]) / alg.gamma
        torch.testing.assert_close(_gae(r, v, dones, last, alg.gamma, alg.lam), st.returns[..., g])
    # advantages: sum_g w_g (A_g - mean) / std
    a = st.returns - st.values
    expected = sum(w * (a[..., g] - a[..., g].mean()) / (a[..., g].std() + 1e-8)
                   for g, w in enumerate(THREE["reward_group_weights"]))
    torch.testing.assert_close(st.advantages.squeeze(-1), expected)
    torch.testing.assert_close(group_advantages(st.returns, st.values, alg.group_weights), st.advantages)


def test_each_groups_value_loss_falls_on_a_fixed_batch():
    alg = filled_ppo(use_clipped_value_loss=False, schedule="fixed", **THREE)  # a fixed learning rate of 1e-3
    first = alg.update()
    for _ in range(20):
        last = alg.update()  # the same rollout again (update() only rewinds the storage's write cursor)
    for name in THREE["reward_groups"]:
        assert last[f"value_{name}"] < 0.5 * first[f"value_{name}"], (name, first, last)
    # the logged total is the mean over the groups (HoST's value loss: the mean over every critic's output)
    torch.testing.assert_close(torch.tensor(last["value"]),
                               torch.tensor([last[f"value_{g}"] for g in THREE["reward_groups"]]).mean(),
                               rtol=1e-4, atol=1e-6)


def test_a_missing_group_reward_is_an_error():
    with pytest.raises(ValueError, match="3 reward groups but 2 weights"):
        get_preset("cpu").algo.__class__(reward_groups=("a", "b", "c"), reward_group_weights=(1.0, 1.0))
    alg = filled_ppo(**THREE)
    alg.act(alg.storage.observations[0])
    with pytest.raises(KeyError, match="reward_groups"):
        alg.process_env_step(alg.storage.observations[0], torch.zeros(32), torch.zeros(32, dtype=torch.bool), {})


def tiny_host_preset(save_interval: int = 2, overlap: bool = True):
    preset = get_preset("host")
    preset.policy.expert_hidden = (32, 16, 16)
    preset.critic_hidden = (32, 32)
    preset.algo.num_steps_per_env, preset.algo.num_mini_batches, preset.algo.num_learning_epochs = 8, 2, 2
    preset.algo.overlap_collection = overlap
    preset.save_interval = save_interval
    return preset


def host_trainer(out, resume: bool = False, **kw) -> Trainer:
    return Trainer(tiny_host_preset(**kw), out, 16, 0, env_factory=fake_env_factory, export_on_finish=False,
                   resume=resume, console=Console(quiet=True))


def test_a_multi_critic_run_checkpoints_and_resumes(tmp_path):
    """The host preset's four critics on the fake env's four reward groups, overlapped collection on: the
    checkpoint restores every critic (and the rest) exactly, and the resumed run goes on."""
    first = host_trainer(tmp_path)
    first.learn(2, progress=False)
    assert len(first.alg.critic.mlp.critics) == len(HOST_GROUPS)
    first.close()
    resumed = host_trainer(tmp_path, resume=True)
    assert resumed.iteration == 2 and parameter_digest(resumed.alg) == parameter_digest(first.alg)
    resumed.learn(4, progress=False)
    assert resumed.iteration == 4 and parameter_digest(resumed.alg) != parameter_digest(first.alg)
    from test_train import tb_scalars

    scalars = tb_scalars(tmp_path)
    assert all(sorted(s for s, _ in scalars[f"Loss/value_{g}"]) == [1, 2, 3, 4] for g in HOST_GROUPS)


def test_a_grouped_preset_refuses_an_env_without_its_groups(tmp_path):
    preset = tiny_host_preset()
    preset.env_overrides["host.enabled"] = False  # the fake env then returns no groups
    with pytest.raises(ValueError, match="returns none"):
        Trainer(preset, tmp_path, 16, 0, env_factory=fake_env_factory, console=Console(quiet=True))


def _interpolation_weights(low: float) -> torch.Tensor:
    """The u of every L2C2 evaluation of one update (the last argument of the networks' call with s_next)."""
    alg, seen = filled_ppo(l2c2_u_low=low), []
    networks = alg._networks_fn

    def spy(*args, **kwargs):
        if len(args) == 5:
            seen.append(args[-1])
        return networks(*args, **kwargs)

    alg._networks_fn = spy
    alg.update()
    return torch.cat(seen)


def test_hosts_smoothness_loss_interpolates_with_u_from_minus_one_to_one():
    """HoST's smoothness loss is L2C2 (eq. 13) with u ~ U(-1, 1) (AlgoCfg.l2c2_u_low); the default stays U(0, 1)."""
    host, ours = _interpolation_weights(-1.0), _interpolation_weights(0.0)
    assert host.min() >= -1 and host.max() <= 1 and (host < -0.5).any() and (host > 0.5).any()
    assert ours.min() >= 0 and ours.max() <= 1
