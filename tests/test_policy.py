"""MoE policy: shapes, gate sums, ablation variants, gradient flow, inference checkpoint and ONNX export."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from fallrec.training.rl.policy import DeterministicPolicy, PolicyCfg, PolicyHead
from fallrec.training.rl.policy_io import CheckpointError, export_onnx, load_policy, save_policy
from fallrec.training.rl.ppo import MoEPPO
from fallrec.training.rl.presets import AlgoCfg

SMALL = PolicyCfg(num_experts=4, expert_hidden=(32, 16, 8), estimator_hidden=(16, 8), encoder_channels=8)
VARIANTS = {
    "moe": SMALL,
    "mlp": dataclasses.replace(SMALL, kind="mlp"),
    "no-height": dataclasses.replace(SMALL, use_height=False),
    "no-cnn": dataclasses.replace(SMALL, use_cnn=False),
    "experts2": dataclasses.replace(SMALL, num_experts=2),
    "loop": dataclasses.replace(SMALL, batched_experts=False),
}


def fake_obs(n: int, seed: int = 0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            "policy": torch.randn(n, 540, generator=g),
            "critic": torch.randn(n, 63, generator=g),
            "height": torch.rand(n, 1, generator=g) * 0.35,
        },
        batch_size=[n],
    )


def filled_ppo(cfg: PolicyCfg, n: int = 16, steps: int = 8, algo: AlgoCfg | None = None) -> MoEPPO:
    """MoEPPO with a rollout of drifting random observations in its storage, returns computed."""
    algo = algo or AlgoCfg(num_steps_per_env=steps, num_learning_epochs=1, num_mini_batches=2)
    obs = fake_obs(n)
    alg = MoEPPO.build(obs, n, 10, cfg, algo, (32, 32))
    with torch.inference_mode():
        for _ in range(steps):
            alg.act(obs)
            obs = obs.apply(lambda x: x + 0.1 * torch.randn_like(x))
            alg.process_env_step(obs, torch.randn(n), torch.rand(n) < 0.1, {"time_outs": torch.zeros(n, dtype=bool)})
        alg.compute_returns(obs)
    return alg


@pytest.mark.parametrize("name", list(VARIANTS))
def test_head_shapes_and_gate_sums(name):
    cfg = VARIANTS[name]
    head = PolicyHead(cfg, 10)
    out = head.forward_all(torch.randn(7, 540))
    assert out.actions.shape == (7, 10) and out.actions.dtype == torch.float32
    if cfg.kind == "mlp":
        assert out.gate_weights is None
    else:
        assert out.gate_weights.shape == (7, cfg.num_experts)
        assert torch.allclose(out.gate_weights.sum(-1), torch.ones(7), atol=1e-6)
        assert (out.gate_weights > 0).all()
    assert (out.height is None) == (not cfg.use_height)
    if out.height is not None:
        assert out.height.shape == (7,)


def test_action_is_gate_weighted_sum_of_experts():
    """Eq. 5: the action equals sum_i w_i a_i computed from the individual experts."""
    head = PolicyHead(SMALL, 10)
    obs = torch.randn(5, 540)
    out = head.forward_all(obs)
    policy_in = torch.cat([out.height.unsqueeze(-1), obs], dim=-1)
    per_expert = head.experts(policy_in)  # (E, B, A)
    expected = (out.gate_weights.t().unsqueeze(-1) * per_expert).sum(0)
    torch.testing.assert_close(out.actions, expected)


def test_batched_experts_match_loop_experts():
    torch.manual_seed(0)
    batched = PolicyHead(SMALL, 10)
    looped = PolicyHead(dataclasses.replace(SMALL, batched_experts=False), 10)
    looped.load_state_dict(
        {k: v for k, v in batched.state_dict().items() if not k.startswith("experts.")}, strict=False
    )
    be, h0 = batched.experts, SMALL.expert_hidden[0]
    for i, expert in enumerate(looped.experts.experts):
        linears = [m for m in expert if isinstance(m, torch.nn.Linear)]
        with torch.no_grad():
            linears[0].weight.copy_(be.first.weight[i * h0 : (i + 1) * h0])
            linears[0].bias.copy_(be.first.bias[i * h0 : (i + 1) * h0])
            for lin, w, b in zip(linears[1:], be.weights, be.biases, strict=True):
                lin.weight.copy_(w[i].t())
                lin.bias.copy_(b[i, 0])
    obs = torch.randn(9, 540)
    torch.testing.assert_close(batched(obs), looped(obs), rtol=1e-5, atol=1e-6)


def test_temporal_encoder_matches_conv1d():
    """The Linear/shift formulation is the paper's 1x1 conv + depthwise-separable conv + pool."""
    from fallrec.training.rl.policy import TemporalEncoder

    enc = TemporalEncoder(36, 8, 8)
    x = torch.randn(4, 15, 36)
    c = x.transpose(1, 2)
    c = torch.nn.functional.elu(
        torch.nn.functional.conv1d(c, enc.pointwise_in.weight[..., None], enc.pointwise_in.bias)
    )
    c = torch.nn.functional.conv1d(c, enc.depthwise_weight.t()[:, None, :], enc.depthwise_bias, padding=1, groups=8)
    c = torch.nn.functional.elu(
        torch.nn.functional.conv1d(c, enc.pointwise_out.weight[..., None], enc.pointwise_out.bias)
    )
    expected = enc.fc(torch.nn.functional.adaptive_avg_pool1d(c, 1).squeeze(-1))
    torch.testing.assert_close(enc(x), expected, rtol=1e-5, atol=1e-6)


def test_gate_depends_on_height_estimate_and_history():
    torch.manual_seed(0)
    head = PolicyHead(SMALL, 10)
    obs = torch.randn(3, 540)
    base = head.forward_all(obs).gate_weights
    with torch.no_grad():
        head.estimator.net[-1].bias += 1.0  # shift the estimate only
    assert not torch.allclose(head.forward_all(obs).gate_weights, base)


def test_gradients_reach_every_expert_gate_encoder_and_estimator():
    alg = filled_ppo(SMALL)
    alg.update()  # grads of the last mini-batch stay on the parameters
    head = alg.actor.mlp
    for name, p in [*head.named_parameters(), *alg.critic.named_parameters()]:
        assert p.grad is not None and p.grad.abs().sum() > 0, f"no gradient reaches {name}"
    for w in [*head.experts.weights, *head.experts.biases]:
        per_expert = w.grad.abs().flatten(1).sum(1)
        assert (per_expert > 0).all(), "an expert gets no gradient"
    first = head.experts.first.weight.grad.view(SMALL.num_experts, -1).abs().sum(1)
    assert (first > 0).all()


def test_estimator_trained_only_by_its_mse():
    """The estimate is detached in the policy path: without the MSE term the estimator gets no gradient."""
    head = PolicyHead(SMALL, 10)
    out = head.forward_all(torch.randn(6, 540))
    out.actions.square().sum().backward()
    assert all(p.grad is None for p in head.estimator.parameters())
    assert all(p.grad is not None for p in head.experts.parameters())


def test_estimator_has_its_own_optimizer_at_fixed_lr():
    alg = filled_ppo(
        SMALL,
        algo=AlgoCfg(
            num_steps_per_env=8, num_learning_epochs=1, num_mini_batches=2, learning_rate=3e-4, desired_kl=1e-9
        ),
    )
    alg.update()  # huge KL vs tiny target: the adaptive schedule lowers the PPO lr
    assert alg.learning_rate < 3e-4
    assert alg.estimator_optimizer.param_groups[0]["lr"] == pytest.approx(1e-3)
    est_ids = {id(p) for p in alg.actor.estimator_parameters()}
    ppo_ids = {id(p) for g in alg.optimizer.param_groups for p in g["params"]}
    assert est_ids and not est_ids & ppo_ids


def test_estimator_learns_height():
    """A few hundred MSE steps on a learnable label cut the estimator error."""
    torch.manual_seed(0)
    head = PolicyHead(SMALL, 10)
    opt = torch.optim.Adam(head.estimator.parameters(), lr=1e-3)
    obs = torch.randn(256, 540)
    target = 0.2 + 0.05 * torch.tanh(obs[:, -4])  # height as a function of the newest frame
    first = None
    for _ in range(200):
        loss = (head.forward_all(obs).height - target).square().mean()
        first = first if first is not None else loss.item()
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < 0.1 * first


@pytest.mark.parametrize("name", ["moe", "mlp", "no-height"])
def test_inference_checkpoint_round_trip(tmp_path, name):
    alg = filled_ppo(VARIANTS[name])
    alg.update()  # non-trivial normalizer statistics
    alg.actor.eval()
    obs = fake_obs(5, seed=1)
    expected = alg.actor(obs)
    save_policy(tmp_path / "policy.pt", alg.actor, {"joint_names": ["j"] * 10, "preset": name})
    policy = load_policy(tmp_path / "policy.pt")
    out = policy.act(obs["policy"])
    torch.testing.assert_close(out.actions, expected)
    assert policy.metadata["preset"] == name
    assert out.height_estimate.shape == (5,)
    if name == "moe":
        torch.testing.assert_close(out.gate_weights.sum(-1), torch.ones(5))
    if name == "mlp":
        assert out.gate_weights is None
    if name == "no-height":
        assert torch.isnan(out.height_estimate).all()
    assert (tmp_path / "policy.pt").stat().st_size < 2_000_000


def test_corrupt_and_mismatched_checkpoints_raise_specific_errors(tmp_path):
    module = DeterministicPolicy(SMALL, 10)
    path = tmp_path / "policy.pt"
    save_policy(path, module, {})
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_policy(tmp_path / "missing.pt")
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(path.read_bytes()[:200])
    with pytest.raises(CheckpointError, match="corrupt or truncated"):
        load_policy(truncated)
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a checkpoint at all")
    with pytest.raises(CheckpointError, match="corrupt or truncated"):
        load_policy(garbage)
    other = tmp_path / "other.pt"
    torch.save({"format": "fallrec-train", "version": 1}, other)
    with pytest.raises(CheckpointError, match="expected 'fallrec-policy'"):
        load_policy(other)
    data = torch.load(path, weights_only=False)
    data["state_dict"]["head.experts.first.weight"] = torch.zeros(3, 3)
    torch.save(data, tmp_path / "shape.pt")
    with pytest.raises(CheckpointError, match=r"shape mismatch.*head\.experts\.first\.weight"):
        load_policy(tmp_path / "shape.pt")
    data = torch.load(path, weights_only=False)
    data["policy_cfg"]["num_experts"] = 5  # config says 5 experts, weights are for 4
    torch.save(data, tmp_path / "cfg.pt")
    with pytest.raises(CheckpointError, match="do not match the model"):
        load_policy(tmp_path / "cfg.pt")


@pytest.mark.parametrize("name", ["moe", "mlp"])
def test_onnx_matches_torch(tmp_path, name):
    ort = pytest.importorskip("onnxruntime")
    import onnx

    alg = filled_ppo(VARIANTS[name])
    alg.update()
    module = DeterministicPolicy.from_actor(alg.actor)
    meta = {
        "joint_names": [f"j{i}" for i in range(10)],
        "kp": [20.0] * 10,
        "kd": [0.5] * 10,
        "default_pose": [0.1] * 10,
        "action_scale": 0.5,
        "obs_layout": {"policy": {"history": 15}},
    }
    export_onnx(tmp_path / "policy.onnx", module, meta)
    obs = fake_obs(33, seed=2)["policy"]
    with torch.no_grad():
        actions, gate, height = module(obs)
    session = ort.InferenceSession(str(tmp_path / "policy.onnx"))
    onnx_actions, onnx_gate, onnx_height = session.run(None, {"obs": obs.numpy()})
    np.testing.assert_allclose(onnx_actions, actions.numpy(), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(onnx_gate, gate.numpy(), rtol=1e-4, atol=1e-6, equal_nan=True)
    np.testing.assert_allclose(onnx_height, height.numpy(), rtol=1e-4, atol=1e-6, equal_nan=True)
    props = {p.key: p.value for p in onnx.load(str(tmp_path / "policy.onnx")).metadata_props}
    for key in ("joint_names", "kp", "kd", "default_pose", "action_scale", "obs_layout"):
        assert key in props
    import json

    assert json.loads(props["joint_names"]) == meta["joint_names"]


@pytest.mark.parametrize("bf16", [False, True])
def test_update_sees_no_policy_change_before_its_first_step(bf16):
    """Rollout and update use the same precision: before any step the PPO KL is ~0, bf16 autocast included.

    Means of O(1) and a small std make bf16 rounding visible: with an fp32 rollout and a bf16 update the KL of
    this setup is ~4e-3."""
    torch.manual_seed(0)
    cfg = dataclasses.replace(SMALL, init_std=0.05)
    algo = AlgoCfg(num_steps_per_env=8, num_learning_epochs=1, num_mini_batches=1, bf16_autocast=bf16)
    obs = fake_obs(16)
    alg = MoEPPO.build(obs, 16, 10, cfg, algo, (32, 32))
    alg.actor.mlp.experts.scale_output_layer(100.0)
    with torch.no_grad():
        alg.actor.mlp.experts.biases[-1].normal_()
    with torch.inference_mode():
        for _ in range(8):
            alg.act(obs)
            obs = obs.apply(lambda x: x + 0.1 * torch.randn_like(x))
            alg.process_env_step(obs, torch.randn(16), torch.zeros(16, dtype=torch.bool), {})
        alg.compute_returns(obs)
    losses = alg.update()
    assert losses["kl"] < 1e-5, losses["kl"]
    assert np.isfinite(list(losses.values())).all()
