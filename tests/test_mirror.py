"""The mirror maps (training/sim/mirror.py) against MuJoCo itself: the mirrored state under mirrored actions gives
the mirrored observations."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from fallrec.training.sim.mirror import history_mirror, joint_mirror, mirror_state, proprio_mirror
from fallrec.training.sim.robot import load_robot
from fallrec.training.sim.rotations import quat_from_axis_angle
from fallrec.training.sim.snapshot import SensorLayout, proprio_frame


@pytest.fixture(scope="module")
def robot():
    return load_robot()


def test_the_maps_are_their_own_inverse_and_swap_the_legs(robot):
    rng = np.random.default_rng(0)
    for m in (joint_mirror(robot), proprio_mirror(robot), history_mirror(robot, 15)):
        x = rng.normal(size=(4, m.dim))
        np.testing.assert_array_equal(m(m(x)), x)
        assert not np.allclose(m(x), x)
    q = np.arange(1.0, 11.0)  # left 1..5, right 6..10 in actuator order
    np.testing.assert_array_equal(joint_mirror(robot)(q), [-6, -7, 8, 9, 10, -1, -2, 3, 4, 5])
    assert history_mirror(robot, 15).dim == 540


def _random_fallen_state(robot, model, rng):
    qpos, qvel = model.qpos0.copy(), np.zeros(model.nv)
    qpos[:3] = rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2), 0.12
    qpos[3:7] = quat_from_axis_angle(rng.normal(size=3), rng.uniform(0.5, 2.5))
    lo, hi = robot.joint_range.T
    qpos[7:] = rng.uniform(lo, hi)
    qvel[:] = rng.normal(scale=0.5, size=model.nv)
    return qpos, qvel


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_mirrored_state_under_mirrored_actions_observes_the_mirrored_frames(robot, seed):
    """Falls onto the floor with contacts: 0.4 s of random PD targets, compared every 20 ms."""
    model = robot.load_model()
    layout = SensorLayout(model, robot.joint_names)
    frame_map, joints = proprio_mirror(robot), joint_mirror(robot)
    rng = np.random.default_rng(seed)
    data, twin = mujoco.MjData(model), mujoco.MjData(model)
    data.qpos[:], data.qvel[:] = _random_fallen_state(robot, model, rng)
    twin.qpos[:], twin.qvel[:] = mirror_state(robot, data.qpos, data.qvel)
    lo, hi = robot.joint_range.T
    worst, contacts = 0.0, 0
    for _ in range(20):
        action = rng.uniform(lo, hi)
        data.ctrl[:], twin.ctrl[:] = action, joints(action)
        for _ in range(10):
            mujoco.mj_step(model, data)
            mujoco.mj_step(model, twin)
            contacts = max(contacts, data.ncon)
        frame = proprio_frame(data.sensordata[None], layout, robot.default_pose, action[None] - robot.default_pose)
        mirrored = proprio_frame(twin.sensordata[None], layout, robot.default_pose,
                                 joints(action)[None] - robot.default_pose)
        worst = max(worst, np.abs(frame_map(frame) - mirrored).max())
    assert contacts > 0  # it hit the floor
    assert worst < 1e-4, worst


def test_a_left_leg_move_is_observed_as_the_right_leg_move_of_the_twin(robot):
    """Not only self-consistent: the map sends a left hip abduction to the right hip's, with its sign."""
    model = robot.load_model()
    data, twin = mujoco.MjData(model), mujoco.MjData(model)
    data.qpos[2] = twin.qpos[2] = 1.0  # in the air
    data.qpos[7 + robot.joint_names.index("left_hip_roll")] = 0.3
    twin.qpos[:], twin.qvel[:] = mirror_state(robot, data.qpos, data.qvel)
    assert twin.qpos[7 + robot.joint_names.index("right_hip_roll")] == pytest.approx(-0.3)
    mujoco.mj_forward(model, data)
    mujoco.mj_forward(model, twin)
    foot, twin_foot = data.site("left_foot").xpos, twin.site("right_foot").xpos
    np.testing.assert_allclose(twin_foot, foot * [1, -1, 1], atol=1e-12)
    assert foot[1] > 0.06  # abducted outward, to +y


# ------------------------------------------------------------------------------------ the policy's mirror loss


def _filled_ppo(robot, lambda_mirror: float, use_l2c2: bool = True, steps: int = 6, n: int = 8, **algo_fields):
    """A small MoE PPO with a rollout of random observations and its update ready to run."""
    import torch
    from tensordict import TensorDict

    from fallrec.training.rl.policy import PolicyCfg
    from fallrec.training.rl.ppo import MoEPPO
    from fallrec.training.rl.presets import AlgoCfg
    from fallrec.training.sim.mirror import policy_mirrors

    torch.manual_seed(0)
    cfg = PolicyCfg(num_experts=2, expert_hidden=(16, 16), estimator_hidden=(8, 8), encoder_channels=4)
    algo = AlgoCfg(num_steps_per_env=steps, num_learning_epochs=1, num_mini_batches=2, lambda_mirror=lambda_mirror,
                   mirror_fraction=0.5, use_l2c2=use_l2c2, l2c2_fraction=0.5, **algo_fields)

    def observation():
        return TensorDict({"policy": 0.3 + 2.0 * torch.randn(n, 540), "critic": torch.randn(n, 63),
                           "height": torch.rand(n, 1)}, [n])

    obs = observation()
    alg = MoEPPO.build(obs, n, 10, cfg, algo, (8,), mirror=policy_mirrors(robot, 15))
    alg.actor.mlp.experts.scale_output_layer(100.0)  # undo the small initial actions: a clearly asymmetric policy
    from fallrec.training.rl.ppo import update_normalization

    update_normalization(alg.actor, TensorDict({"policy": 1.0 + 3.0 * torch.randn(64, 540)}, [64]))
    with torch.inference_mode():
        for _ in range(steps):
            alg.act(obs)
            obs = observation()
            alg.process_env_step(obs, torch.randn(n), torch.zeros(n, dtype=torch.bool), {})
        alg.compute_returns(obs)
    return alg


@pytest.mark.parametrize("use_l2c2", [True, False])
def test_the_mirror_term_is_the_policys_disagreement_with_its_mirror_image(robot, use_l2c2):
    """Recomputed from raw observations: mirror them, normalize, run the head, compare with the mirrored actions."""
    import torch

    from fallrec.training.sim.mirror import policy_mirrors

    alg = _filled_ppo(robot, 1.0, use_l2c2)
    history, joints = policy_mirrors(robot, 15)
    raw = alg.storage.observations.flatten(0, 1)["policy"]
    batch, inputs = next(iter(alg._mini_batches()))
    with torch.no_grad():
        _, terms, _ = alg._losses(batch, inputs)
        rows = raw[inputs.rows[:inputs.mirrored_actor.shape[0]]]
        mirrored_raw = rows[:, torch.as_tensor(history.index)] * torch.as_tensor(history.sign, dtype=torch.float32)
        norm = alg.actor.obs_normalizer
        np.testing.assert_allclose(inputs.mirrored_actor.numpy(), norm(mirrored_raw).numpy(), rtol=1e-4, atol=1e-4)
        mine = alg.actor.mlp.forward_all(norm(rows)).actions
        theirs = alg.actor.mlp.forward_all(norm(mirrored_raw)).actions
        diff = (theirs - torch.as_tensor(joints(mine.numpy()), dtype=torch.float32)).abs()
        expected = torch.where(diff < 1.0, 0.5 * diff.square(), diff - 0.5).sum(-1).mean()  # Huber, delta 1
    assert expected.item() > 1e-3  # the random policy is not symmetric
    assert terms["mirror"].item() == pytest.approx(expected.item(), rel=1e-4)


def test_the_mirror_loss_makes_the_policy_symmetric_and_is_absent_at_zero_weight(robot):
    """Steps on one rollout (its mini-batches again and again): the mirror term falls to a fraction of itself.
    (A fixed learning rate: the adaptive-KL rule would stop the steps once the policy has moved.)"""
    alg = _filled_ppo(robot, 50.0, schedule="fixed")
    terms = []
    for _ in range(40):
        for batch, inputs in alg._mini_batches():
            loss, step_terms, _ = alg._losses(batch, inputs)
            alg._step(loss)
            terms.append(step_terms["mirror"].item())
    assert terms[-1] < 0.1 * terms[0], terms[::10]
    assert "mirror" not in _filled_ppo(robot, 0.0).update()
    assert "mirror" in _filled_ppo(robot, 1.0).update()


def test_an_update_with_the_mirror_loss_needs_the_maps(robot):
    import torch
    from tensordict import TensorDict

    from fallrec.training.rl.policy import PolicyCfg
    from fallrec.training.rl.ppo import MoEPPO
    from fallrec.training.rl.presets import AlgoCfg

    obs = TensorDict({"policy": torch.zeros(2, 540), "critic": torch.zeros(2, 63), "height": torch.zeros(2, 1)}, [2])
    alg = MoEPPO.build(obs, 2, 10, PolicyCfg(num_experts=2), AlgoCfg(num_steps_per_env=2, lambda_mirror=1.0), (8,))
    with pytest.raises(ValueError, match="mirror maps"):
        next(iter(alg._mini_batches()))
    with pytest.raises(ValueError, match="lambda_mirror must be >= 0"):
        MoEPPO.build(obs, 2, 10, PolicyCfg(num_experts=2), AlgoCfg(num_steps_per_env=2, lambda_mirror=-1.0), (8,))


def test_a_mirror_stage_trains_on_the_real_env_and_logs_its_term(tmp_path):
    """Two iterations of `--stage mirror` on FallRecoveryEnv (the trainer takes the maps from env.robot)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from fallrec.training.rl.presets import apply_overrides, get_preset, staged_preset
    from fallrec.training.rl.trainer import Trainer

    preset = staged_preset(get_preset("cpu"), "mirror")
    apply_overrides(preset, {"policy.expert_hidden": (32, 16, 16), "policy.estimator_hidden": (32, 16),
                             "critic_hidden": (32, 32), "algo.num_steps_per_env": 8, "algo.num_mini_batches": 2,
                             "env.resets.bank_size_per_posture": 16})
    trainer = Trainer(preset, tmp_path, 8, 0, export_on_finish=False)
    trainer.learn(2, progress=False)
    trainer.close()
    acc = EventAccumulator(str(tmp_path / "tb"))
    acc.Reload()
    values = [e.value for e in acc.Scalars("Loss/mirror")]
    assert len(values) == 2 and all(v > 0.0 for v in values)
