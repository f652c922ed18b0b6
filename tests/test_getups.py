"""Starts along recorded get-ups (the reverse curriculum): the bank, the env's `getup` resets, the recorder."""

import numpy as np
import pytest
import torch
from conftest import small_env_cfg

from fallrec.training.sim.config import GetupStartCfg
from fallrec.training.sim.curriculum import ReverseCurriculum
from fallrec.training.sim.env import FallRecoveryEnv
from fallrec.training.sim.resets import GetupBank, GetupBankError


def synthetic_bank(env: FallRecoveryEnv, frames: int = 11) -> GetupBank:
    """Two 'get-ups' interpolating from a supine pose to standing, frame k at k * 0.04 s, base moving up."""
    stand = env.pose_bank.poses["stand"][0]
    qpos, qvel = [], []
    for lying in env.pose_bank.poses["supine"][:2]:
        w = np.linspace(0.0, 1.0, frames)[:, None]
        q = (1 - w) * lying + w * stand
        q[:, 3:7] /= np.linalg.norm(q[:, 3:7], axis=1, keepdims=True)
        v = np.zeros((frames, env.model.nv))
        v[:, 2] = 0.5  # rising
        qpos.append(q)
        qvel.append(v)
    return GetupBank(np.concatenate(qpos), np.concatenate(qvel), np.array([0, frames]),
                     np.array([frames - 1, frames - 1]), 0.04, np.array(["supine", "supine"]))


def getup_env(tmp_path, n=16, fraction=1.0, slope_deg=None, **getup):
    base = FallRecoveryEnv(small_env_cfg(), num_envs=1, seed=0)
    path = tmp_path / "getups.npz"
    synthetic_bank(base).save(path, base.robot.name)
    base.close()
    cfg = small_env_cfg()
    cfg.randomization.enabled = False
    cfg.terrain.slope_fraction = 0.0 if slope_deg is None else 1.0
    cfg.terrain.slope_deg = (slope_deg or 0.0, slope_deg or 0.0)
    cfg.resets.arbitrary_fraction = cfg.resets.stand_fraction = cfg.resets.crouch_fraction = 0.0
    cfg.getup_starts = GetupStartCfg(fraction=fraction, path=str(path), **getup)
    return FallRecoveryEnv(cfg, num_envs=n, seed=1)


def test_bank_samples_only_the_last_depth_part_before_the_stand(tmp_path):
    env = FallRecoveryEnv(small_env_cfg(), num_envs=1, seed=0)
    bank = synthetic_bank(env)
    rng = np.random.default_rng(0)
    _, _, t = bank.sample(rng, 0.2, 2000)
    assert t.min() >= 0.8 * 10 * 0.04 - 1e-9 and t.max() <= 10 * 0.04 + 1e-9
    assert len(np.unique(np.round(t, 6))) == 3  # frames 8, 9, 10
    _, _, t = bank.sample(rng, 1.0, 2000)
    assert t.min() == 0.0 and len(np.unique(np.round(t, 6))) == 11  # depth 1 reaches the fallen start
    qpos, qvel, _ = bank.sample(rng, 1.0, 5)
    assert (qpos[:, :2] == 0).all() and (qvel[:, 2] == 0.5).all()


def test_bank_round_trip_and_clear_errors(tmp_path):
    env = FallRecoveryEnv(small_env_cfg(), num_envs=1, seed=0)
    bank = synthetic_bank(env)
    path = tmp_path / "g.npz"
    bank.save(path, env.robot.name)
    loaded = GetupBank.load(path, env.model, env.robot.name)
    np.testing.assert_allclose(loaded.qpos, bank.qpos, atol=1e-6)
    assert loaded.stand.tolist() == bank.stand.tolist() and loaded.frame_dt == pytest.approx(0.04)
    with pytest.raises(GetupBankError, match="recorded for robot"):
        GetupBank.load(path, env.model, "other_robot")
    with pytest.raises(GetupBankError, match="fallrec-record-getups"):
        GetupBank.load(tmp_path / "missing.npz", env.model, env.robot.name)
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(GetupBankError, match="not a get-up recording"):
        GetupBank.load(tmp_path / "bad.npz", env.model, env.robot.name)
    with pytest.raises(GetupBankError, match="inconsistent"):
        GetupBank(bank.qpos, bank.qvel, bank.start, bank.stand + 5, 0.04)


def test_getup_starts_begin_along_the_recording_with_its_clock(tmp_path):
    env = getup_env(tmp_path, depth_init=0.2)
    names = np.array(env.posture_order)[env.posture_id]
    assert (names == "getup").all()
    # depth 0.2: frames 8-10 of 10 -> bases high up, phi's clock at 0.32-0.40 s, the rising velocity kept
    assert (env.recovery_offset >= 0.32 - 1e-9).all() and (env.recovery_offset <= 0.4 + 1e-9).all()
    assert (env.qvel[:, 2] == 0.5).all()
    assert (env.snapshot.base_height > 0.2).all()
    env.step(torch.zeros(16, 10))
    np.testing.assert_allclose(env.recovery_time, env.recovery_offset + env.step_dt)


def test_getup_starts_rotate_onto_slopes(tmp_path):
    env = getup_env(tmp_path, n=4, slope_deg=15.0)
    assert (env.ground_normal[:, 2] < np.cos(np.deg2rad(14))).all()
    normal = env.ground_normal
    v = env.qvel[:, :3]
    # the recorded velocity was straight up: on a tilted ground it points along that ground's normal
    np.testing.assert_allclose(v / np.linalg.norm(v, axis=1, keepdims=True), normal, atol=1e-6)


def test_mixed_resets_keep_the_probe_on_fallen_starts(tmp_path):
    env = getup_env(tmp_path, n=64, fraction=0.5)
    names = np.array(env.posture_order)[env.posture_id]
    assert 10 < (names == "getup").sum() < 54 and (names != "getup").any()
    assert (env.recovery_offset[names != "getup"] == 0).all()


def test_reverse_curriculum_deepens_on_success_and_resumes():
    rc = ReverseCurriculum(GetupStartCfg(fraction=0.3, depth_init=0.1, depth_step=0.2, window_episodes=10))
    rc.update(np.ones(5, bool))
    assert rc.depth == 0.1  # window not full yet
    rc.update(np.ones(5, bool))
    assert rc.depth == pytest.approx(0.3)
    rc.update(np.zeros(10, bool))
    assert rc.depth == pytest.approx(0.3)  # a failing window holds the depth
    for _ in range(10):
        rc.update(np.ones(10, bool))
    assert rc.depth == 1.0
    other = ReverseCurriculum(GetupStartCfg())
    other.load_state_dict(rc.state_dict())
    assert other.depth == 1.0 and other.window.last_rate == 1.0


def test_env_checkpoint_carries_the_reverse_curriculum(tmp_path):
    env = getup_env(tmp_path, n=4)
    env.reverse_curriculum.depth = 0.7
    state = env.state_dict()
    other = getup_env(tmp_path, n=4)
    other.load_state_dict(state)
    assert other.reverse_curriculum.depth == 0.7
    del state["reverse_curriculum"]  # checkpoints from before getup starts still load
    other.load_state_dict(state)


def test_bad_getup_settings_are_rejected(tmp_path):
    cfg = small_env_cfg()
    cfg.getup_starts = GetupStartCfg(fraction=0.8)
    with pytest.raises(ValueError, match="sum to"):
        FallRecoveryEnv(cfg, num_envs=2)
    cfg.getup_starts = GetupStartCfg(fraction=0.2, depth_init=0.0)
    with pytest.raises(ValueError, match="depth_init"):
        FallRecoveryEnv(cfg, num_envs=2)
    cfg.getup_starts = GetupStartCfg(fraction=0.2, path=str(tmp_path / "none.npz"))
    with pytest.raises(GetupBankError, match="no get-up recording"):
        FallRecoveryEnv(cfg, num_envs=2)


@pytest.mark.slow
def test_recorder_keeps_planner_get_ups_up_to_a_quiet_stand():
    from fallrec.training.planner.getups import record_getups

    bank, summary = record_getups(4, seconds=6.0, seed=0, hold_s=0.5, nthread=1)
    assert summary["stood"] >= 3, summary
    assert len(bank) == summary["stood"]
    ends = bank.start + bank.stand
    assert (bank.qpos[bank.start, 2] < 0.15).all(), "each trajectory begins lying on the ground"
    assert (bank.qpos[ends, 2] > 0.28).all(), "and ends standing"
    assert (np.linalg.norm(bank.qvel[ends, :3], axis=1) < 0.5).all(), "quietly: after 0.5 s of unbroken standing"
