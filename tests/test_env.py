import numpy as np
import pytest
import torch
from conftest import small_env_cfg

from fallrec.training.sim.env import PROPRIO_DIM, FallRecoveryEnv
from fallrec.training.sim.resets import POSTURES


def make_env(n=8, seed=0, randomize=True, **kw):
    cfg = small_env_cfg(**kw)
    cfg.randomization.enabled = randomize
    if not randomize:
        cfg.terrain.slope_fraction = 0.0
    return FallRecoveryEnv(cfg, num_envs=n, seed=seed)


def test_observation_groups_and_shapes():
    env = make_env(4)
    obs = env.get_observations()
    assert obs["policy"].shape == (4, 15 * PROPRIO_DIM)
    assert obs["height"].shape == (4, 1)
    assert obs["critic"].shape[0] == 4
    obs, rew, dones, extras = env.step(torch.zeros(4, 10))
    assert rew.shape == (4,) and dones.dtype == torch.bool and "time_outs" in extras
    for v in obs.values():
        assert torch.isfinite(v).all()
    # The policy's history holds no privileged value: base height is not among its entries.
    assert not torch.isclose(obs["policy"], obs["height"]).all(1).any()


@pytest.mark.parametrize("posture,axis,sign", [("supine", 0, -1), ("prone", 0, 1), ("left", 1, 1), ("right", 1, -1)])
def test_fallen_postures_land_in_their_orientation(posture, axis, sign):
    env = make_env(16, randomize=False)
    env.reset_envs(np.arange(16), posture)
    g = env.snapshot.proj_gravity
    # Gravity points out of the side the robot lies on (supine: chest up -> gravity along body -x).
    assert (sign * g[:, axis] > 0.7).mean() >= 0.9, g
    assert (env.snapshot.base_height < 0.15).all()


def test_stand_reset_and_pd_hold_stays_up():
    env = make_env(4, randomize=False)
    env.reset_envs(np.arange(4), "stand")
    for _ in range(int(3.0 / env.step_dt)):
        env.step(torch.zeros(4, 10))
    assert (env.snapshot.base_height > 0.3).all(), env.snapshot.base_height
    assert (env.snapshot.uprightness > 0.97).all()
    assert env.getup_stage.tolist() == [3, 3, 3, 3]


def test_randomized_values_stay_in_range():
    env = make_env(64)
    r, p = env.cfg.randomization, env.params
    for name, rng in [("base_mass_delta", r.base_mass_delta_kg), ("motor_strength", r.motor_strength),
                      ("kp_scale", r.kp_scale), ("kd_scale", r.kd_scale), ("friction", r.friction),
                      ("restitution", r.restitution), ("com_offset", r.com_offset_m)]:
        v = getattr(p, name)
        assert v.min() >= rng[0] and v.max() <= rng[1], name
        assert v.std() > 0, f"{name} not randomized"
    assert p.action_latency.min() >= 0 and p.action_latency.max() <= 8
    assert p.obs_latency.max() <= 8 and p.obs_latency.std() > 0
    assert np.rad2deg(p.slope).max() <= env.cfg.terrain.slope_deg[1] + 1e-9
    # The values reach the per-robot models.
    base = env.model.body("base").id
    for i in range(3):
        assert env.models[i].body_mass[base] == pytest.approx(env.model.body_mass[base] + p.base_mass_delta[i])
        assert env.models[i].geom_friction[0, 0] == pytest.approx(p.friction[i])
        assert env.models[i].actuator_gainprm[0, 0] == pytest.approx(
            env.model.actuator_gainprm[0, 0] * p.kp_scale[i] * p.motor_strength[i])


def test_switched_off_randomization_is_nominal():
    env = make_env(8, randomize=False)
    assert (env.params.base_mass_delta == 0).all() and (env.params.motor_strength == 1).all()
    assert (env.params.action_latency == 0).all() and (env.params.slope == 0).all()


def test_injected_nan_resets_only_that_robot():
    env = make_env(6)
    for _ in range(3):
        env.step(torch.zeros(6, 10))
    before = env.episode_length_buf.clone()
    env.state[2, env._qvel] = np.nan
    obs, rew, dones, extras = env.step(torch.zeros(6, 10))
    assert dones.tolist() == [False, False, True, False, False, False]
    assert not extras["time_outs"][2]
    assert env.unstable_count == 1
    assert env.episode_length_buf[2] == 0
    others = [0, 1, 3, 4, 5]
    assert (env.episode_length_buf[others] == before[others] + 1).all()
    assert torch.isfinite(obs["policy"]).all() and torch.isfinite(rew).all()


def test_nan_action_is_neutralized():
    env = make_env(2)
    a = torch.zeros(2, 10)
    a[0, 0] = float("nan")
    obs, rew, _, _ = env.step(a)
    assert torch.isfinite(obs["policy"]).all() and torch.isfinite(rew).all()


def test_same_seed_same_rollout():
    def run(seed):
        env = make_env(4, seed=seed)
        gen = torch.Generator().manual_seed(1)
        out = []
        for _ in range(20):
            obs, rew, _, _ = env.step(torch.randn(4, 10, generator=gen))
            out.append(obs["policy"].clone())
        return torch.stack(out)

    a, b, c = run(0), run(0), run(1)
    assert torch.equal(a, b)
    assert not torch.equal(a, c)


def test_time_outs_at_episode_end():
    env = make_env(3, episode_s=0.2)
    for _ in range(env.max_episode_length):
        _, _, dones, extras = env.step(torch.zeros(3, 10))
    assert dones.all() and extras["time_outs"].all()
    assert "Episode/success" in extras["log"] and "Episode_Reward/head_height" in extras["log"]
    assert (env.episode_length_buf == 0).all()


def test_slope_heights_are_measured_from_the_tilted_ground():
    env = make_env(2, randomize=False)
    env.set_terrain(np.arange(2), 15.0, 30.0)
    env.reset_envs(np.arange(2), "stand")
    # The pose is carried onto the slope: height above the slope is the flat-ground height.
    assert env.snapshot.base_height == pytest.approx(env.robot.nominal_base_height, abs=0.01)
    # ... while the world z of the base differs (the ground is tilted through the origin).
    assert env.snapshot.base_pos[:, 2] != pytest.approx(env.robot.nominal_base_height, abs=1e-3)


def test_pushes_change_base_velocity():
    env = make_env(2, randomize=False)
    env.reset_envs(np.arange(2), "stand")
    env.push(np.array([0]), np.array([[0.5, 0.0]]))
    assert env.qvel[0, 0] == pytest.approx(0.5) and env.qvel[1, 0] == 0.0


def test_unknown_posture_and_bad_settings_are_rejected():
    env = make_env(2)
    with pytest.raises(ValueError, match="unknown posture"):
        env.reset_envs(np.arange(2), "handstand")
    with pytest.raises(ValueError, match="slope"):
        env.set_terrain(np.arange(2), 80.0)
    cfg = small_env_cfg()
    cfg.randomization.friction = (1.0, 0.1)
    with pytest.raises(ValueError, match="friction"):
        FallRecoveryEnv(cfg, num_envs=1)
    cfg = small_env_cfg()
    cfg.randomization.action_latency_s = (0.0, 0.2)
    with pytest.raises(ValueError, match="action_latency_s"):
        FallRecoveryEnv(cfg, num_envs=1)
    assert set(POSTURES) >= {"supine", "prone", "left", "right", "arbitrary", "stand"}


def test_assist_force_pulls_the_head_up():
    def head_height_after(fraction):
        cfg = small_env_cfg()
        cfg.randomization.enabled, cfg.terrain.slope_fraction = False, 0.0
        cfg.curriculum.assist_force_init, cfg.curriculum.assist_force = fraction, fraction > 0
        env = FallRecoveryEnv(cfg, num_envs=8, seed=0)
        env.reset_envs(np.arange(8), "supine")
        hold = torch.from_numpy(env.actions.astype(np.float32))  # the start action holds the settled pose
        for _ in range(50):
            env.step(hold)
        return env.snapshot.head_height.mean()

    assert head_height_after(0.8) > head_height_after(0.0) + 0.05


def test_phi_is_one_for_standing_starts():
    env = make_env(4, randomize=False)
    env.reset_envs(np.arange(2), "stand")
    env.reset_envs(np.arange(2, 4), "supine")
    env.step(torch.zeros(4, 10))
    assert (env.recovery_time[:2] == 0).all() and (env.recovery_time[2:] > 0).all()


def test_history_is_ordered_oldest_first():
    env = make_env(3, randomize=False)
    actions = [torch.full((3, 10), 0.01 * k) for k in range(20)]
    for a in actions:
        obs, _, _, _ = env.step(a)
    prev_action = obs["policy"].view(3, 15, PROPRIO_DIM)[:, :, 20:30]  # the 'previous action' slot of each frame
    expected = torch.stack([actions[k][0, 0] for k in range(5, 20)])
    torch.testing.assert_close(prev_action[0, :, 0], expected)


# ------------------------------------------------------------------ learning aids of the fixed learner


def test_a_robot_that_stood_and_falls_ends_its_episode():
    env = make_env(4, randomize=False)
    env.reset_envs(np.arange(4), "stand")
    env.step(torch.zeros(4, 10))
    assert env.has_stood.all()
    lying = env.pose_bank.sample("supine", env.rng)
    env.state[1, env._qpos] = lying  # knocked flat in one step (the env keeps has_stood for robot 1)
    obs, _, dones, extras = env.step(torch.zeros(4, 10))
    assert dones.tolist() == [False, True, False, False]
    assert not extras["time_outs"][1], "a fall is terminal, not a time-out"
    assert extras["log"]["Episode/fell_after_standing"].tolist() == [1.0]
    assert extras["log"]["Episode/success"].tolist() == [0.0]
    assert not env.has_stood[1]  # the new episode has not stood yet


def test_fall_penalty_is_charged_once_on_the_falling_step():
    rewards = []
    for penalty in (0.0, 10.0):
        env = make_env(2, randomize=False)
        env.cfg.termination.fall_penalty = penalty
        env.reset_envs(np.arange(2), "stand")
        env.step(torch.zeros(2, 10))
        env.state[1, env._qpos] = env.pose_bank.sample("supine", env.rng)
        _, reward, dones, _ = env.step(torch.zeros(2, 10))
        assert dones.tolist() == [False, True]
        rewards.append(reward)
    assert rewards[0][1] - rewards[1][1] == pytest.approx(10.0, abs=1e-5)
    assert rewards[0][0] == pytest.approx(rewards[1][0])  # the robot still standing pays nothing
    env.cfg.termination.fall_penalty = -1.0
    with pytest.raises(ValueError, match="fall_penalty"):
        env.cfg.validate()


def test_fall_termination_can_be_switched_off_and_spares_robots_that_never_stood():
    env = make_env(2, randomize=False)
    env.cfg.termination.fall_after_stand = False
    env.reset_envs(np.arange(2), "stand")
    env.step(torch.zeros(2, 10))
    env.state[0, env._qpos] = env.pose_bank.sample("prone", env.rng)
    assert not env.step(torch.zeros(2, 10))[2].any()
    env.cfg.termination.fall_after_stand = True
    env.reset_envs(np.arange(2), "supine")  # lying from the start: never stood, never terminated
    for _ in range(10):
        assert not env.step(torch.zeros(2, 10))[2].any()


def test_the_unassisted_probe_runs_the_real_task():
    cfg = small_env_cfg(probe_fraction=0.25)
    cfg.terrain.slope_fraction = 1.0
    cfg.resets.arbitrary_fraction, cfg.resets.stand_fraction, cfg.resets.crouch_fraction = 0.0, 0.5, 0.5
    env = FallRecoveryEnv(cfg, num_envs=64, seed=0)
    env.schedule.set_iteration(0)  # a training run at its start: randomization at ramp_start_scale
    env.reset_envs(np.arange(64))
    probe = env.probe
    assert probe.sum() == 16 and probe[-16:].all()
    names = np.array(env.posture_order)[env.posture_id]
    assert set(names[probe]) <= {"supine", "prone", "left", "right"}
    assert set(names[~probe]) <= {"stand", "crouch"}
    assert (env.params.slope[probe] == 0).all() and (env.params.slope[~probe] > 0).all()
    kp = env.params.kp_scale  # U(0.8, 1.2) at full width; the ramp starts at a quarter of it
    assert np.abs(kp[~probe] - 1).max() <= cfg.curriculum.ramp_start_scale * 0.2 + 1e-9
    assert np.ptp(kp[probe]) > 0.1
    forces = []
    run = env._rollout.rollout

    def spy(models, datas, initial_state, control, **kw):
        forces.append(control[:, 0, env.model.nu:].reshape(64, env.model.nbody, 6)[:, env._base_body, 2].copy())
        return run(models, datas, initial_state, control, **kw)

    env._rollout.rollout = spy
    env.step(torch.zeros(64, 10))
    assert (forces[0][probe] == 0).all() and (forces[0][~probe] > 0).all(), "the assist must spare only the probe"


def test_unassisted_success_is_logged_for_the_probe_only():
    env = FallRecoveryEnv(small_env_cfg(probe_fraction=0.5), num_envs=4, seed=0)
    env.episode_length_buf[:] = env.max_episode_length - 1
    _, _, dones, extras = env.step(torch.zeros(4, 10))
    assert dones.all()
    assert len(extras["log"]["Episode/unassisted_success"]) == 2 and len(extras["log"]["Episode/success"]) == 2


def test_training_schedule_withdraws_the_assist_and_ramps_randomization():
    cfg = small_env_cfg()
    c = cfg.curriculum
    c.assist_zero_iteration, c.ramp_full_iteration, c.ramp_start_scale = 100, 50, 0.2
    env = FallRecoveryEnv(cfg, num_envs=2, seed=0)
    assert env.assist_fraction == c.assist_force_init and env.schedule.randomization_scale == 1.0  # not training
    env.schedule.set_iteration(0)
    assert env.assist_fraction == pytest.approx(c.assist_force_init) and env.schedule.randomization_scale == 0.2
    env.schedule.set_iteration(25)
    assert env.assist_fraction == pytest.approx(0.75 * c.assist_force_init)
    assert env.schedule.randomization_scale == pytest.approx(0.6)
    env.schedule.set_iteration(100)
    assert env.assist_fraction == 0.0 and env.schedule.randomization_scale == 1.0
    env.assist.fraction = 0.1  # the success-gated decay also still applies: the smaller of the two wins
    env.schedule.set_iteration(10)
    assert env.assist_fraction == 0.1


def test_env_state_dict_resumes_the_random_stream_and_curricula():
    a, b = FallRecoveryEnv(small_env_cfg(), num_envs=4, seed=0), FallRecoveryEnv(small_env_cfg(), num_envs=4, seed=5)
    for _ in range(3):
        a.step(torch.zeros(4, 10))
    a.assist.fraction, a.velocity_curriculum.level = 0.3, 0.7
    a.posture_curriculum.mean_height[:] = [0.1, 0.2, 0.3, 0.25]
    a.schedule.set_iteration(42)
    b.load_state_dict(a.state_dict())
    assert (b.assist.fraction, b.velocity_curriculum.level, b.schedule.iteration) == (0.3, 0.7, 42)
    np.testing.assert_array_equal(b.posture_curriculum.mean_height, a.posture_curriculum.mean_height)
    a.reset_envs(np.arange(4))
    b.reset_envs(np.arange(4))
    np.testing.assert_array_equal(a.posture_id, b.posture_id)
    np.testing.assert_array_equal(a.params.friction, b.params.friction)
    np.testing.assert_array_equal(a.qpos, b.qpos)


def test_crouched_starts_are_on_their_feet_with_bent_knees():
    env = make_env(32, randomize=False)
    env.reset_envs(np.arange(32), "crouch")
    s = env.snapshot
    knee = [env.robot.joint_names.index(n) for n in ("left_knee", "right_knee")]
    assert (s.q[:, knee] > env.robot.default_pose[knee] + 0.1).mean() > 0.8
    assert (s.contacts[:, :2] > 0).all(1).mean() > 0.5, "both feet should touch the ground in most crouches"
    assert (s.base_height > env.robot.stage2_base_height).mean() > 0.8
    assert (env.recovery_time == 0).all(), "crouched starts are not paced by phi(t)"


def test_low_friction_slopes_do_not_explode():
    """Friction 0.1-0.2 on 15 degree slopes under flailing actions: with 8 solver iterations 17 of 400 robots went
    unstable within 3 s; the MJCF's 20 iterations gave 0."""
    cfg = small_env_cfg()
    r = cfg.randomization
    for name in ("base_mass_delta_kg", "link_mass_scale", "com_offset_m", "motor_strength", "kp_scale", "kd_scale",
                 "restitution", "action_latency_s", "obs_latency_s"):
        setattr(r, name, None)
    r.friction, r.push_mps = (0.1, 0.2), None
    cfg.terrain.slope_fraction, cfg.terrain.slope_deg = 1.0, (15.0, 15.0)
    cfg.termination.fall_after_stand = False
    env = FallRecoveryEnv(cfg, num_envs=200, seed=0)
    g = torch.Generator().manual_seed(0)
    for _ in range(150):
        env.step(torch.randn(200, 10, generator=g))
    assert env.unstable_count == 0


def _stuck_replay_env(n=8, probe_fraction=0.0, **replay):
    cfg = small_env_cfg(probe_fraction=probe_fraction)
    cfg.terrain.slope_fraction = 0.0
    cfg.resets.arbitrary_fraction = cfg.resets.stand_fraction = cfg.resets.crouch_fraction = 0.0
    for k, v in {"fraction": 1.0, "min_records": 1, "capacity": 64, **replay}.items():
        setattr(cfg.stuck_replay, k, v)
    return FallRecoveryEnv(cfg, num_envs=n, seed=0)


def _finish_all(env):
    """Time out every robot's episode on the next step (lying still with zero actions: none stands)."""
    env.episode_length_buf[:] = env.max_episode_length - 1
    return env.step(torch.zeros(env.num_envs, 10))


def test_stuck_starts_are_recorded_and_replayed_whole():
    env = _stuck_replay_env()
    _finish_all(env)
    assert env.stuck_replay.size == 0, "nothing is recorded during the first episode length (partial episodes)"
    env._step_count = env.max_episode_length + 1
    env.reset_envs(np.arange(8))  # fresh, non-replayed starts; buffer still empty so nothing is replayed
    assert not env.replayed.any()
    starts, com, postures = env.start_qpos.copy(), env.params.com_offset.copy(), env.posture_id.copy()
    _, _, dones, extras = _finish_all(env)
    assert dones.all() and env.stuck_replay.size == 8 and env.stuck_replay.added == 8
    # Every new episode (fraction 1) replays one of the recorded starts: pose, posture and parameters together.
    assert env.replayed.all()
    base = env.model.body("base").id
    for i in range(8):
        k = np.flatnonzero((starts == env.start_qpos[i]).all(1))
        assert len(k) >= 1, "a replayed start is one of the recorded poses"
        np.testing.assert_array_equal(env.params.com_offset[i], com[k[0]])
        assert env.posture_id[i] == postures[k[0]]
        np.testing.assert_allclose(env.models[i].body_ipos[base], env.model.body_ipos[base] + com[k[0]])
    # A replayed start that stays stuck is not recorded again, and its outcome is logged apart.
    _, _, _, extras = _finish_all(env)
    assert env.stuck_replay.added == 8
    assert extras["log"]["Episode/stuck_replay_success"].tolist() == [0.0] * 8
    assert extras["log"]["Curriculum/stuck_replay_records"] == 8.0


def test_stuck_replay_takes_flat_ground_from_its_records():
    """Only flat-ground stuck starts are recorded, and a replay takes its record's ground: replayed starts are
    flat whatever the terrain settings say (why the `slopes` stage replays on a fifth of the fallen starts only,
    rl/presets.py)."""
    env = _stuck_replay_env(n=16, fraction=0.5)
    env._step_count = env.max_episode_length + 1
    env.reset_envs(np.arange(16))  # flat starts (slope fraction 0), recorded when they end stuck
    _finish_all(env)
    assert env.stuck_replay.size > 0
    env.cfg.terrain.slope_fraction, env.cfg.terrain.slope_deg = 1.0, (10.0, 15.0)
    added = env.stuck_replay.added
    for _ in range(3):
        env.reset_envs(np.arange(16))
        assert env.replayed.any() and (~env.replayed).any()
        assert (env.params.slope[env.replayed] == 0.0).all()
        assert (np.rad2deg(env.params.slope[~env.replayed]) >= 10.0 - 1e-9).all()
        _finish_all(env)  # these end stuck too: the sloped ones are not recorded, replayed ones never again
    assert env.stuck_replay.added == added


def test_stuck_replay_records_sloped_starts_where_a_foot_can_rest():
    """With `record_slopes`, a stuck start on a slope is recorded where mu >= tan(slope), and its replay lies on
    the record's slope again; below that friction (standing still impossible) it is not recorded."""
    env = _stuck_replay_env(n=16, fraction=1.0, record_slopes=True)
    env.cfg.terrain.slope_fraction, env.cfg.terrain.slope_deg = 1.0, (15.0, 15.0)
    env.cfg.randomization.friction = (0.1, 0.5)  # either side of tan 15 deg = 0.268
    env._step_count = env.max_episode_length + 1
    env.reset_envs(np.arange(16))
    gripping = env.params.friction >= np.tan(np.deg2rad(15.0))
    assert gripping.any() and (~gripping).any(), "the draw must fall on both sides of tan 15 deg"
    slopes, headings, friction = env.params.slope.copy(), env.params.heading.copy(), env.params.friction.copy()
    _finish_all(env)
    assert env.stuck_replay.added == gripping.sum()
    np.testing.assert_array_equal(np.sort(env.stuck_replay.records["friction"][:env.stuck_replay.size]),
                                  np.sort(friction[gripping]))
    assert env.replayed.all()
    for i in range(16):  # each replay lies on its record's ground, tilted as the record was
        k = np.flatnonzero(friction == env.params.friction[i])
        assert len(k) == 1 and gripping[k[0]]
        assert env.params.slope[i] == slopes[k[0]] and env.params.heading[i] == headings[k[0]]
        np.testing.assert_allclose(env.ground_normal[i], env.params.ground_normal(np.array([i]))[0])
    assert (np.rad2deg(env.params.slope) > 14.9).all()


def test_stuck_replay_spares_the_probe_and_robots_that_stood():
    env = _stuck_replay_env(n=8, probe_fraction=0.5)
    env._step_count = env.max_episode_length + 1
    env.has_stood[:2] = True  # they stood (and timed out standing): not stuck
    _finish_all(env)
    assert env.stuck_replay.added == 6, "the probe's stuck starts are recorded too (it is only read)"
    assert not env.replayed[env.probe].any() and env.replayed[~env.probe].all()


def test_stuck_replay_buffer_is_a_ring_that_survives_a_resume_with_another_capacity():
    from fallrec.training.sim.config import StuckReplayCfg
    from fallrec.training.sim.curriculum import StuckReplay

    buf = StuckReplay(StuckReplayCfg(fraction=0.5, capacity=3, min_records=2))
    buf.add(x=np.array([0.0]))
    assert not buf.choose(np.random.default_rng(0), 100).any(), "below min_records nothing is replayed"
    buf.add(x=np.arange(1.0, 5.0))
    assert sorted(buf.records["x"].tolist()) == [2.0, 3.0, 4.0] and buf.added == 5
    assert 30 < buf.choose(np.random.default_rng(0), 100).sum() < 70
    small = StuckReplay(StuckReplayCfg(capacity=2))
    small.load_state_dict(buf.state_dict())
    assert sorted(small.records["x"].tolist()) == [3.0, 4.0] and small.added == 5  # the newest that fit
    assert StuckReplay(StuckReplayCfg()).state_dict()["size"] == 0
    empty = StuckReplay(StuckReplayCfg())
    empty.load_state_dict(StuckReplay(StuckReplayCfg()).state_dict())
    assert empty.size == 0


def test_stuck_replay_state_resumes_and_bad_settings_are_rejected():
    a = _stuck_replay_env()
    a._step_count = a.max_episode_length + 1
    _finish_all(a)
    b = _stuck_replay_env()
    b.load_state_dict(a.state_dict())
    assert b.stuck_replay.size == 8
    np.testing.assert_array_equal(b.stuck_replay.records["qpos"], a.stuck_replay.records["qpos"])
    for bad in ({"fraction": 1.5}, {"capacity": 0}, {"min_records": 100, "capacity": 10}):
        cfg = small_env_cfg()
        for k, v in bad.items():
            setattr(cfg.stuck_replay, k, v)
        with pytest.raises(ValueError, match="stuck_replay"):
            cfg.validate()


def test_stuck_replay_loads_a_buffer_saved_with_end_poses():
    """The stuck-end-replay runs kept each record's end pose too; their buffers still load (the pose is dropped)."""
    env = _stuck_replay_env()
    env._step_count = env.max_episode_length + 1
    _finish_all(env)
    state = env.state_dict()
    records = state["stuck_replay"]["records"]
    records["end_qpos"] = records["qpos"].copy()
    other = _stuck_replay_env()
    other.load_state_dict(state)
    assert other.stuck_replay.size == 8 and "end_qpos" not in other.stuck_replay.records
    other.reset_envs(np.arange(8))
    assert other.replayed.all()
    assert all((other.stuck_replay.records["qpos"][:8] == q).all(1).any() for q in other.start_qpos)
