import numpy as np
import pytest

from fallrec.training.sim.rewards import (
    AdaptiveSigma,
    RewardInputs,
    action_rate_penalty,
    action_smoothness_penalty,
    base_orientation_reward,
    f_tol,
    getup_stage_of,
    head_height_reward,
    joint_position_limit_penalty,
    joint_velocity_limit_penalty,
    phi,
    stability_errors,
)
from fallrec.training.sim.robot import load_robot
from fallrec.training.sim.snapshot import Snapshot


def test_f_tol_hand_values():
    # Inside the bounds: 1. At one margin outside: value_at_margin. Half a margin: value^(1/4) (Gaussian).
    assert f_tol(np.array([0.5]), (0.46, np.inf), 0.46, 0.1)[0] == 1.0
    assert f_tol(np.array([0.0]), (0.46, np.inf), 0.46, 0.1)[0] == pytest.approx(0.1)
    assert f_tol(np.array([0.23]), (0.46, np.inf), 0.46, 0.1)[0] == pytest.approx(0.1 ** 0.25)
    assert f_tol(np.array([0.5]), (0.0, 0.4), 0.3, 0.05)[0] == pytest.approx(0.05 ** ((0.1 / 0.3) ** 2))
    assert f_tol(np.array([0.94]), (0.99, np.inf), 1.0, 0.05)[0] == pytest.approx(0.05 ** (0.05 ** 2))


def test_phi_eq11():
    t = np.array([0.0, 0.5, 1.0, 1.999, 2.0, 3.0, -1.0])
    np.testing.assert_allclose(phi(t, 2.0), [1.0, -0.75, -0.5, 1.999 / 2 - 1, 1.0, 1.0, 1.0])


def _snapshot(n=2, **kw):
    r = load_robot()
    base = dict(
        q=np.tile(r.default_pose, (n, 1)), dq=np.zeros((n, 10)), tau=np.zeros((n, 10)), gyro=np.zeros((n, 3)),
        base_quat=np.tile([1.0, 0, 0, 0], (n, 1)), proj_gravity=np.tile([0, 0, -1.0], (n, 1)),
        base_pos=np.tile([0, 0, r.target_base_height], (n, 1)), base_linvel=np.zeros((n, 3)),
        base_height=np.full(n, r.target_base_height), head_height=np.full(n, 0.5),
        head_pos=np.tile([0, 0, 0.5], (n, 1)),
        left_foot_pos=np.tile([0, 0.06, 0.0], (n, 1)), right_foot_pos=np.tile([0, -0.06, 0.0], (n, 1)),
        left_foot_height=np.zeros(n), right_foot_height=np.zeros(n), left_foot_up=np.ones(n),
        right_foot_up=np.ones(n), contacts=np.zeros((n, 3), bool))
    base.update(kw)
    return Snapshot(**base), r


def _inputs(s, r, **kw):
    n = len(s.q)
    d = dict(s=s, robot=r, action=np.zeros((n, 10)), prev_action=np.zeros((n, 10)), prev_action2=np.zeros((n, 10)),
             joint_acc=np.zeros((n, 10)), joint_velocity_limit=15.0, base_velocity_limit=1.5,
             sigma={"base_angular_velocity": 0.5, "base_linear_velocity": 0.2, "base_height": 0.05,
                    "body_posture": 10.0, "body_deviation": 0.5}, errors=stability_errors(s, r))
    d.update(kw)
    return RewardInputs(**d)


def test_posture_terms_hand_values():
    s, r = _snapshot(head_height=np.array([0.5, 0.0]), proj_gravity=np.array([[0, 0, -1.0], [-1.0, 0, 0]]))
    x = _inputs(s, r)
    np.testing.assert_allclose(head_height_reward(x), [1.0, 0.1 ** ((0.47 / 0.47) ** 2)])
    np.testing.assert_allclose(base_orientation_reward(x), [1.0, 0.05 ** (0.99 ** 2)])


def test_regularization_terms_hand_values():
    s, r = _snapshot()
    a, a1, a2 = np.zeros((2, 10)), np.zeros((2, 10)), np.zeros((2, 10))
    a[0, 0], a1[0, 0], a2[0, 0] = 1.0, 0.5, 0.5
    x = _inputs(s, r, action=a, prev_action=a1, prev_action2=a2)
    np.testing.assert_allclose(action_rate_penalty(x), [0.25, 0.0])
    np.testing.assert_allclose(action_smoothness_penalty(x), [0.25, 0.0])
    q = np.tile(r.default_pose, (2, 1))
    q[0, 3] = r.joint_range[3, 1] + 0.1  # knee 0.1 rad past its upper limit
    q[1, 2] = r.joint_range[2, 0] - 0.2  # hip pitch 0.2 rad below its lower limit
    dq = np.zeros((2, 10))
    dq[0, 0] = 20.0
    s2, _ = _snapshot(q=q, dq=dq)
    x2 = _inputs(s2, r)
    np.testing.assert_allclose(joint_position_limit_penalty(x2), [0.1, 0.2], atol=1e-12)
    np.testing.assert_allclose(joint_velocity_limit_penalty(x2), [5.0, 0.0])


def test_stability_errors_zero_at_target_and_symmetric_pose():
    s, r = _snapshot()
    e = stability_errors(s, r)
    for k, v in e.items():
        np.testing.assert_allclose(v, 0.0, atol=1e-12, err_msg=k)
    # A left hip roll of +0.2 mirrored by a right hip roll of -0.2 is symmetric.
    q = np.tile(r.default_pose, (2, 1))
    q[:, 1], q[:, 6] = 0.2, -0.2
    s2, _ = _snapshot(q=q)
    np.testing.assert_allclose(stability_errors(s2, r)["body_deviation"], 0.0, atol=1e-12)


def test_stages_follow_base_height():
    r = load_robot()
    h = np.array([0.05, r.stage2_base_height, 0.2, r.stage3_base_height, 0.34])
    np.testing.assert_array_equal(getup_stage_of(h, r), [1, 2, 2, 3, 3])


def test_adaptive_sigma_tightens_and_is_bounded():
    sig = AdaptiveSigma(rate=0.5, min_fraction=0.1, enabled=True)
    small = {k: np.full(4, 1e-6) for k in sig.sigma}
    for _ in range(50):
        sig.update(small, np.ones(4, bool))
    assert sig.sigma["base_height"] == pytest.approx(0.005)  # lower bound 0.1 * 0.05
    fixed = AdaptiveSigma(rate=0.5, min_fraction=0.1, enabled=False)
    fixed.update(small, np.ones(4, bool))
    assert fixed.sigma["base_height"] == 0.05


def test_standing_foot_speed_costs_foot_motion_in_stage_three_only():
    from fallrec.training.sim.rewards import REWARD_TERMS, standing_foot_speed_penalty

    s, r = _snapshot(n=3)
    v = np.array([[[0.3, 0.4], [0.0, 0.0]], [[1.0, 0.0], [0.0, 2.0]], [[1.0, 0.0], [0.0, 2.0]]])
    x = _inputs(s, r, getup_stage=np.array([3, 3, 2]), foot_velocity=v)
    np.testing.assert_allclose(standing_foot_speed_penalty(x), [0.25, 5.0, 0.0])  # |v|^2 summed, stage III only
    assert {t.name: t.weight for t in REWARD_TERMS}["standing_foot_speed"] == 0.0  # off in the paper's reward


def test_stance_width_costs_a_split_as_the_base_rises():
    from fallrec.training.sim.rewards import REWARD_TERMS, stance_width_penalty

    r = load_robot()
    h2, h3 = r.stage2_base_height, r.stage3_base_height
    feet_y = np.array([0.06, 0.21, 0.21, 0.21, 0.21])   # half the distance: 12 cm apart, then a 42 cm split
    height = np.array([h3, h3 + 0.05, h3, 0.5 * (h2 + h3), h2 - 0.02])
    s, _ = _snapshot(n=5, base_height=height, left_foot_pos=np.stack([np.zeros(5), feet_y, np.zeros(5)], 1),
                     right_foot_pos=np.stack([np.zeros(5), -feet_y, np.zeros(5)], 1))
    excess = 0.42 - r.stance_width_max
    np.testing.assert_allclose(stance_width_penalty(_inputs(s, r)), [0.0, excess, excess, 0.5 * excess, 0.0])
    assert {t.name: t.weight for t in REWARD_TERMS}["stance_width"] == 0.0  # off in the paper's reward


def test_smooth_stage_switches_the_foot_speed_cost_on_in_the_env():
    import torch
    from conftest import small_env_cfg

    from fallrec.training.rl.presets import STAGES
    from fallrec.training.sim.env import FallRecoveryEnv

    def run(weights):
        cfg = small_env_cfg()
        cfg.randomization.enabled = False
        cfg.rewards.term_weight_overrides = weights
        env = FallRecoveryEnv(cfg, num_envs=4, seed=0)
        env.reset_envs(np.arange(4), posture="stand")
        total = 0.0
        for _ in range(10):
            _, rew, _, _ = env.step(torch.full((4, 10), 2.0) * torch.tensor([1.0, -1.0] * 5))  # kick the legs
            total += rew.numpy()
        return total, env

    weights = STAGES["smooth"][1]["env.rewards.term_weight_overrides"]
    plain, _ = run({})
    smooth, _ = run(weights)
    assert (smooth < plain).any() and (smooth <= plain + 1e-9).all()
