"""Auxiliary losses (eq. 7-9), L2C2 (eq. 13) and the L2C2 pairing of consecutive rollout states."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict

from fallrec.training.rl import aux_losses as aux
from fallrec.training.rl.policy import PolicyCfg
from fallrec.training.rl.ppo import MoEPPO
from fallrec.training.rl.presets import AlgoCfg


def hard_assignment(batch: int, experts: int) -> torch.Tensor:
    """Each sample routed entirely to one expert, experts owning disjoint, equally sized sample sets."""
    return torch.eye(experts).repeat(batch // experts, 1)


def test_balance_zero_at_uniform_and_maximal_at_collapse():
    n = 6
    assert aux.balance_loss(torch.full((32, n), 1 / n)).item() == pytest.approx(0.0, abs=1e-12)
    # Uniform on average is enough: a balanced hard assignment is also 0.
    assert aux.balance_loss(hard_assignment(36, n)).item() == pytest.approx(0.0, abs=1e-12)
    collapsed = torch.zeros(32, n)
    collapsed[:, 2] = 1.0
    expected = ((1 - 1 / n) ** 2 + (n - 1) / n**2) / n
    assert aux.balance_loss(collapsed).item() == pytest.approx(expected)
    skewed = torch.softmax(torch.randn(64, n) + torch.arange(n), dim=-1)
    assert 0 < aux.balance_loss(skewed).item() < expected


def test_jsd_zero_for_identical_and_ln2_for_disjoint():
    p = torch.softmax(torch.randn(1, 50), dim=-1)
    assert aux.pairwise_jsd(torch.cat([p, p]))[0, 1].item() == pytest.approx(0.0, abs=1e-6)
    disjoint = torch.tensor([[0.5, 0.5, 0.0, 0.0], [0.0, 0.0, 0.3, 0.7]])
    assert aux.pairwise_jsd(disjoint)[0, 1].item() == pytest.approx(math.log(2), abs=1e-6)


def test_jsd_symmetric_bounded_and_zero_on_diagonal():
    d = torch.softmax(torch.randn(5, 40) * 3, dim=-1)
    jsd = aux.pairwise_jsd(d)
    torch.testing.assert_close(jsd, jsd.t())
    assert (jsd.diagonal().abs() < 1e-6).all()
    assert ((jsd >= 0) & (jsd <= math.log(2) + 1e-6)).all()


def test_assignment_distributions_normalise_each_expert_over_the_batch():
    w = torch.softmax(torch.randn(20, 4), dim=-1)
    q = aux.expert_assignment_distributions(w)
    assert q.shape == (4, 20)
    torch.testing.assert_close(q.sum(1), torch.ones(4))
    torch.testing.assert_close(q[1], w[:, 1] / w[:, 1].sum())


def test_diversity_loss_maximal_for_uniform_gate_zero_for_disjoint_experts():
    n = 6
    assert aux.diversity_loss(torch.full((30, n), 1 / n)).item() == pytest.approx(math.log(2), abs=1e-6)
    assert aux.diversity_loss(hard_assignment(30, n)).item() == pytest.approx(0.0, abs=1e-6)
    soft = torch.softmax(torch.randn(30, n), dim=-1)
    assert 0 < aux.diversity_loss(soft).item() < math.log(2)


def test_diversity_gradient_pushes_experts_apart():
    """A gradient step on L_div from a nearly uniform gate raises the mean pairwise JSD."""
    torch.manual_seed(0)
    logits = (0.1 * torch.randn(64, 4)).requires_grad_()
    before = aux.mean_pairwise_jsd(torch.softmax(logits, -1)).item()
    opt = torch.optim.SGD([logits], lr=50.0)
    for _ in range(20):
        opt.zero_grad()
        aux.diversity_loss(torch.softmax(logits, -1)).backward()
        opt.step()
    assert aux.mean_pairwise_jsd(torch.softmax(logits, -1)).item() > before + 0.05


def test_interpolation_endpoints():
    s, s_next = torch.randn(4, 3), torch.randn(4, 3)
    torch.testing.assert_close(aux.interpolate_states(s, s_next, torch.zeros(4)), s)
    torch.testing.assert_close(aux.interpolate_states(s, s_next, torch.ones(4)), s_next)
    mid = aux.interpolate_states(s, s_next, torch.full((4,), 0.5))
    torch.testing.assert_close(mid, 0.5 * (s + s_next))


def test_l2c2_zero_on_identical_states_and_masks_invalid_pairs():
    f = torch.nn.Linear(3, 2)
    s = torch.randn(8, 3)
    valid = torch.ones(8, dtype=torch.bool)
    assert aux.masked_l2c2(f(s), f(s.clone()), valid).item() == 0.0
    s_hat = s + 1.0
    assert aux.masked_l2c2(f(s), f(s_hat), valid).item() > 0.0
    none_valid = torch.zeros(8, dtype=torch.bool)
    assert aux.masked_l2c2(f(s), f(s_hat), none_valid).item() == 0.0
    half = torch.arange(8) < 4
    sq = (f(s) - f(s_hat)).square().sum(-1)
    assert aux.masked_l2c2(f(s), f(s_hat), half).item() == pytest.approx(sq[:4].mean().item(), rel=1e-5)


def _ppo_with_indexed_storage(num_envs: int, steps: int, dones: torch.Tensor) -> MoEPPO:
    """Storage whose observations encode (t, env) so the L2C2 partner of each sample can be checked."""
    cfg = PolicyCfg(num_experts=2, expert_hidden=(8, 8, 8), estimator_hidden=(8, 8), encoder_channels=4)
    algo = AlgoCfg(num_steps_per_env=steps, num_learning_epochs=1, num_mini_batches=2)
    obs = TensorDict(
        {"policy": torch.zeros(num_envs, 540), "critic": torch.zeros(num_envs, 63), "height": torch.zeros(num_envs, 1)},
        batch_size=[num_envs],
    )
    alg = MoEPPO.build(obs, num_envs, 10, cfg, algo, (8,))
    st = alg.storage
    for t in range(steps):
        for n in range(num_envs):
            st.observations["policy"][t, n, 0] = t
            st.observations["policy"][t, n, 1] = n
    st.dones.copy_(dones.view(steps, num_envs, 1).byte())
    st.distribution_params = (torch.zeros(steps, num_envs, 10), torch.ones(steps, num_envs, 10))
    return alg


def test_l2c2_partners_are_next_step_of_same_env_and_skip_episode_ends():
    steps, n = 5, 4
    dones = torch.zeros(steps, n, dtype=torch.bool)
    dones[1, 2] = True  # env 2's episode ends at step 1: (s_1, s_2) of env 2 is no transition
    alg = _ppo_with_indexed_storage(n, steps, dones)
    seen = 0
    obs = alg.storage.observations.flatten(0, 1)["policy"]
    for _, inputs in alg._mini_batches():
        t, env = obs[inputs.rows, 0], obs[inputs.rows, 1]
        t_next, env_next = obs[inputs.next_rows, 0], obs[inputs.next_rows, 1]
        for k in range(len(t)):
            expect_valid = t[k] < steps - 1 and not dones[int(t[k]), int(env[k])]
            assert bool(inputs.next_valid[k]) == bool(expect_valid)
            if expect_valid:
                assert t_next[k] == t[k] + 1 and env_next[k] == env[k]
            seen += 1
    assert seen == steps * n


def test_l2c2_zero_when_consecutive_states_are_identical():
    """Through the whole PPO update: a rollout of constant observations gives exactly zero L2C2 terms."""
    cfg = PolicyCfg(num_experts=2, expert_hidden=(8, 8, 8), estimator_hidden=(8, 8), encoder_channels=4)
    algo = AlgoCfg(num_steps_per_env=4, num_learning_epochs=1, num_mini_batches=1)
    obs = TensorDict({"policy": torch.randn(6, 540), "critic": torch.randn(6, 63), "height": torch.rand(6, 1)}, [6])
    alg = MoEPPO.build(obs, 6, 10, cfg, algo, (8,))
    with torch.inference_mode():
        for _ in range(4):
            alg.act(obs)
            alg.process_env_step(obs, torch.randn(6), torch.zeros(6, dtype=torch.bool), {})
        alg.compute_returns(obs)
    losses = alg.update()
    assert losses["l2c2_policy"] == 0.0 and losses["l2c2_value"] == 0.0
    assert losses["height_mse"] > 0.0 and "balance" in losses and "diversity" in losses
