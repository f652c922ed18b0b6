"""Issue 9: the cheaper PPO update (rollout normalized once, L2C2 interpolation inside the networks' call, the
estimator's backward on the loss rows only, two-pass batch variance in the normalizer update) learns the same as
a straightforward update: one `update()` against a reference written here from the method's definition."""

from __future__ import annotations

import copy

import pytest
import torch
import torch.nn as nn
from ppo_reference import filled_ppo, reference_losses
from rsl_rl.storage import RolloutStorage

from fallrec.training.rl.policy import HeadOutput, PolicyCfg, PolicyHead
from fallrec.training.rl.ppo import MoEPPO, update_normalization
from fallrec.training.rl.presets import AlgoCfg


def reference_update(alg: MoEPPO) -> dict[str, float]:
    """rsl_rl's PPO update loop (one permutation, mini-batches of it every epoch), gathering raw observations per
    mini-batch, the library's normalizer update at the end. Same random draws as MoEPPO.update."""
    st = alg.storage
    n_envs, total = st.num_envs, st.num_envs * st.num_transitions_per_env
    mb = total // alg.num_mini_batches
    obs_all = st.observations.flatten(0, 1)
    dones = st.dones.flatten(0, 1).squeeze(-1)
    flat = {k: getattr(st, k).flatten(0, 1) for k in ("actions", "values", "returns", "actions_log_prob", "advantages")}
    old_params = [p.flatten(0, 1) for p in st.distribution_params]
    indices = torch.randperm(alg.num_mini_batches * mb)
    num_l2c2 = alg._l2c2_rows(mb)
    params = (alg.actor.policy_parameters(), list(alg.critic.parameters()), alg.actor.estimator_parameters())
    sums: dict[str, float] = {}
    for _ in range(alg.num_learning_epochs):
        for i in range(alg.num_mini_batches):
            rows = indices[i * mb:(i + 1) * mb]
            batch = RolloutStorage.Batch(
                actions=flat["actions"][rows], values=flat["values"][rows], advantages=flat["advantages"][rows],
                returns=flat["returns"][rows], old_actions_log_prob=flat["actions_log_prob"][rows],
                old_distribution_params=tuple(p[rows] for p in old_params))
            valid = (dones[rows] == 0) & (rows < total - n_envs)
            next_obs = obs_all[(rows + n_envs).clamp(max=total - 1)]
            u = torch.rand(num_l2c2)
            loss, terms = reference_losses(alg, batch, obs_all[rows], next_obs, valid, u)
            for opt in (alg.optimizer, alg.estimator_optimizer):
                opt.zero_grad()
            loss.backward()
            for group in params:
                nn.utils.clip_grad_norm_(group, alg.max_grad_norm)
            alg.optimizer.step()
            alg.estimator_optimizer.step()
            for key, value in terms.items():
                sums[key] = sums.get(key, 0.0) + float(value.detach())
    alg.actor.update_normalization(obs_all)
    alg.critic.update_normalization(obs_all)
    return {key: value / (alg.num_learning_epochs * alg.num_mini_batches) for key, value in sums.items()}


def _state(alg: MoEPPO) -> dict[str, torch.Tensor]:
    return {**{f"actor.{k}": v for k, v in alg.actor.state_dict().items()},
            **{f"critic.{k}": v for k, v in alg.critic.state_dict().items()}}


@pytest.mark.parametrize("l2c2_fraction", [1.0, 0.25])
def test_update_equals_the_reference_update(l2c2_fraction):
    new, ref = filled_ppo(l2c2_fraction=l2c2_fraction), filled_ppo(l2c2_fraction=l2c2_fraction)  # identical
    before = {k: v.clone() for k, v in _state(new).items()}
    torch.manual_seed(1)
    new_losses = new.update()
    torch.manual_seed(1)
    ref_losses = reference_update(ref)
    assert new_losses.keys() == ref_losses.keys()
    assert ref_losses["l2c2_policy"] > 1e-4 and ref_losses["kl"] > 1e-4  # nothing trivially zero
    for key, value in ref_losses.items():
        assert new_losses[key] == pytest.approx(value, rel=1e-5, abs=1e-7), key
    assert new.learning_rate == ref.learning_rate
    # Norm-wise: Adam divides by sqrt(v), so an element with a near-zero gradient turns rounding noise into a
    # visible step (seen: 2 of 2e5 weights off by 2e-6, 4e-5 of that tensor's largest weight).
    moved = 0
    for key, value in _state(ref).items():
        got, step = _state(new)[key].double(), (value - before[key]).double()
        assert (got - value).norm() <= 1e-5 * value.double().norm(), key
        assert (got - value).norm() <= 1e-4 * step.norm(), key  # the update itself, not only the sum
        moved += bool(step.norm() > 0)
    assert moved > len(before) // 2  # the update moved parameters and normalizer statistics


def test_normalizer_update_equals_the_librarys():
    alg = filled_ppo(num_envs=16, steps=4)
    obs = alg.storage.observations.flatten(0, 1).apply(lambda x: 4.0 * x - 2.0)
    for model in (alg.actor, alg.critic):
        ref = copy.deepcopy(model)
        for k in range(3):
            batch = obs.apply(lambda x, k=k: x + k)  # the running mean moves, so every term of the rule counts
            ref.update_normalization(batch)
            update_normalization(model, batch)
        for key, value in ref.obs_normalizer.state_dict().items():
            torch.testing.assert_close(model.obs_normalizer.state_dict()[key], value, rtol=1e-6, atol=1e-6, msg=key)
    frozen = copy.deepcopy(alg.actor)
    frozen.obs_normalizer.eval()  # no learning in eval: the library's rule, untouched
    state = {k: v.clone() for k, v in frozen.obs_normalizer.state_dict().items()}
    update_normalization(frozen, obs)
    assert all(torch.equal(v, state[k]) for k, v in frozen.obs_normalizer.state_dict().items())


def test_estimator_grad_rows_change_only_which_rows_the_estimator_learns_from():
    torch.manual_seed(0)
    head = PolicyHead(PolicyCfg(num_experts=3, expert_hidden=(16, 8, 8), estimator_hidden=(16, 8)), 10)
    obs, target = torch.randn(12, 540), torch.rand(5)

    def grads(**kw) -> tuple[HeadOutput, list[torch.Tensor]]:
        head.zero_grad()
        out = head.forward_all(obs, **kw)
        ((out.height[:5] - target).square().mean() + out.actions.square().sum()).backward()
        return out, [p.grad.clone() for p in head.parameters()]

    (full, g_full), (split, g_split) = grads(), grads(estimator_grad_rows=5)
    for a, b in zip(full, split, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-7)
    for a, b in zip(g_full, g_split, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-7)
    assert split.height.requires_grad


def test_an_actor_normalizer_past_its_until_keeps_its_statistics_while_the_critics_learns():
    alg = filled_ppo(actor_normalizer_until=32)  # filled_ppo sets the normalizers from one batch of 32 rows
    actor = {k: v.clone() for k, v in alg.actor.obs_normalizer.state_dict().items()}
    critic = {k: v.clone() for k, v in alg.critic.obs_normalizer.state_dict().items()}
    weights = [p.detach().clone() for p in alg.actor.policy_parameters()]
    alg.update()
    assert all(torch.equal(v, actor[k]) for k, v in alg.actor.obs_normalizer.state_dict().items())
    assert not torch.equal(alg.critic.obs_normalizer.state_dict()["_mean"], critic["_mean"])
    assert any(not torch.equal(p, w) for p, w in zip(alg.actor.policy_parameters(), weights, strict=True))
    with pytest.raises(ValueError, match="actor_normalizer_until"):
        AlgoCfg(actor_normalizer_until=-1)


def test_a_frozen_actor_leaves_the_policy_and_the_learning_rate_while_the_critic_learns():
    alg = filled_ppo()
    alg.actor_frozen = True
    actor = [p.detach().clone() for p in alg.actor.policy_parameters()]
    critic = [p.detach().clone() for p in alg.critic.parameters()]
    estimator = [p.detach().clone() for p in alg.actor.estimator_parameters()]
    lr = alg.learning_rate
    alg.update()
    assert all(torch.equal(p, w) for p, w in zip(alg.actor.policy_parameters(), actor, strict=True))
    assert any(not torch.equal(p, w) for p, w in zip(alg.critic.parameters(), critic, strict=True))
    assert any(not torch.equal(p, w) for p, w in zip(alg.actor.estimator_parameters(), estimator, strict=True))
    assert alg.learning_rate == lr
    alg.actor_frozen = False  # and it learns again
    for _ in range(2):
        alg.storage.step = alg.storage.num_transitions_per_env  # the same rollout, once more
        alg.update()
    assert any(not torch.equal(p, w) for p, w in zip(alg.actor.policy_parameters(), actor, strict=True))
