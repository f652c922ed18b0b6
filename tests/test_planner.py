"""Predictive-sampling planner: config validation, splines, the sampler on trivial objectives, unstable
candidates, rollout fidelity against the env, and (slow) standing up from the four fallen postures."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch
from conftest import small_trial_cfg

from fallrec.training.planner import CostWeights, PlannerCfg, PredictiveSampler
from fallrec.training.planner.bench import label_cost
from fallrec.training.planner.spline import interpolate, shift
from fallrec.training.sim.env import FallRecoveryEnv
from fallrec.training.sim.resets import FALLEN_POSTURES


def quiet_env(num_envs: int, seed: int = 0) -> FallRecoveryEnv:
    """A trial env: no randomization, flat ground, no assist force, nothing ends an episode early."""
    return FallRecoveryEnv(small_trial_cfg(), num_envs=num_envs, seed=seed)


@pytest.fixture(scope="module")
def env():
    e = quiet_env(2)
    yield e
    e.close()


# ------------------------------------------------------------------------------------------------ config


@pytest.mark.parametrize("change, message", [
    ({"horizon_s": 0.0}, "horizon_s must be > 0"),
    ({"num_candidates": 0}, "num_candidates and hold_candidates must be >= 1"),
    ({"hold_candidates": 0}, "num_candidates and hold_candidates must be >= 1"),
    ({"knot_spacing_s": 0.25}, "does not divide horizon_s"),
    ({"knot_spacing_s": 1.2}, r"knot_spacing_s must lie in \(0, horizon_s"),
    ({"knot_spacing_s": 0.0}, r"knot_spacing_s must lie in \(0, horizon_s"),
    ({"noise_rad": -0.1}, "noise_rad and hold_noise_rad must be >= 0"),
    ({"replan_interval_s": 0.0}, r"replan_interval_s must lie in \(0, horizon_s"),
    ({"replan_interval_s": 2.0}, r"replan_interval_s must lie in \(0, horizon_s"),
    ({"nthread": -1}, "nthread must be >= 0"),
    ({"cost": CostWeights(uprightness=(1.0, -1.0))}, r"cost.uprightness must be \(getting up, holding\) weights"),
    ({"cost": CostWeights(default_pose=(1.0,))}, "cost.default_pose must be a pair"),
    ({"cost": CostWeights(blend_height=(0.3, 0.2))}, "cost.blend_height must be an increasing"),
])
def test_impossible_configs_are_refused(change, message):
    cfg = PlannerCfg(**change)
    with pytest.raises(ValueError, match=message):
        cfg.validate()


def test_config_must_fit_the_control_rate(env):
    PlannerCfg().validate(env.step_dt)  # the default fits
    with pytest.raises(ValueError, match="replan_interval_s 0.03 is not a whole number of control steps"):
        PredictiveSampler(env, PlannerCfg(replan_interval_s=0.03))


# ------------------------------------------------------------------------------------------------ splines


def test_spline_interpolates_and_shifts():
    knots = np.array([[[0.0], [1.0], [3.0]]])  # knots at 0, 0.1, 0.2 s
    out = interpolate(knots, 0.1, np.array([0.0, 0.05, 0.1, 0.15, 0.2, 0.5]))[0, :, 0]
    assert np.allclose(out, [0.0, 0.5, 1.0, 2.0, 3.0, 3.0])  # linear inside, held flat after the end
    moved = shift(knots, 0.1, 0.05)[0, :, 0]
    assert np.allclose(moved, [0.5, 2.0, 3.0])
    per_row = shift(np.concatenate([knots, knots]), 0.1, np.array([0.0, 0.1]))[:, :, 0]
    assert np.allclose(per_row, [[0.0, 1.0, 3.0], [1.0, 3.0, 3.0]])


# ------------------------------------------------------------------------------------------------ sampler


def test_capture_point_leads_the_base_by_its_velocity_on_flat_and_tilted_ground(env):
    """capture_over_feet: |base - feet midpoint + v sqrt(h / g)| along the ground. Still, it is the base's own
    distance; moving back towards the feet at the right speed, zero; the normal component of v is ignored."""
    from fallrec.training.planner.cost import GRAVITY, HorizonFeatures

    lay = env.layout
    sensors = np.zeros((3, 1, lay.size))
    sensors[:, 0, lay.quat] = (1.0, 0.0, 0.0, 0.0)
    sensors[:, 0, lay.left_foot_pos], sensors[:, 0, lay.right_foot_pos] = (0.0, 0.05, 0.0), (0.0, -0.05, 0.0)
    sensors[:, 0, lay.base_pos] = (0.1, 0.0, 0.3)
    back = -0.1 / np.sqrt(0.3 / GRAVITY)
    sensors[:, 0, lay.base_linvel] = [(0.0, 0.0, 0.0), (back, 0.0, 0.0), (back, 0.0, 2.0)]
    targets = np.zeros((3, 1, env.num_actions))
    flat = HorizonFeatures.from_sensors(sensors, lay, np.tile([0.0, 0.0, 1.0], (3, 1)), targets)
    np.testing.assert_allclose(flat.capture_over_feet[:, 0], [0.1, 0.0, 0.0], atol=1e-12)
    # Ground tilted about x: heights and the horizontal plane follow its normal.
    normal = np.array([0.0, -np.sin(0.2), np.cos(0.2)])
    tilted = HorizonFeatures.from_sensors(sensors[:1], lay, normal[None], targets[:1])
    offset = np.array([0.1, 0.0, 0.3])
    offset -= offset @ normal * normal
    np.testing.assert_allclose(tilted.capture_over_feet[0, 0], np.linalg.norm(offset), atol=1e-12)
    np.testing.assert_allclose(tilted.base_height[0, 0], np.array([0.1, 0.0, 0.3]) @ normal, atol=1e-12)


def test_a_stand_that_still_moves_costs_less_than_a_still_squat(env):
    """The holding terms are paid only near standing, so without a price on not standing a robot that has just
    arrived, still moving, costs more than one staying in a deep squat, and the sampler would stay down."""
    from fallrec.training.planner.cost import GRAVITY, HorizonFeatures, StandingCost

    robot, j = env.robot, env.num_actions
    pose = np.tile(robot.default_pose, (2, 1, 1))
    squat, stand = 0, 1
    features = HorizonFeatures(
        q=pose, dq=np.zeros((2, 1, j)), base_height=np.array([[0.21], [robot.target_base_height]]),
        head_height=np.array([[0.35], [robot.target_head_height]]), uprightness=np.array([[0.9], [0.99]]),
        base_linvel=np.array([[[0.0, 0.0, 0.0]], [[0.4, 0.0, 0.0]]]), gyro=np.array([[[0.0, 0.0, 0.0]], [[3.0, 0, 0]]]),
        capture_over_feet=np.array([[0.0], [0.03 + 0.4 * np.sqrt(robot.target_base_height / GRAVITY)]]),
        feet_height=np.zeros((2, 1, 2)), targets=pose + 0.2)
    cost = StandingCost(robot)
    terms = cost.terms(features)
    np.testing.assert_allclose(terms["not_standing"][:, 0], 1.0 - cost.blend(features.base_height,
                                                                          features.uprightness)[:, 0])
    assert cost.blend(features.base_height, features.uprightness)[:, 0].tolist() == [0.0, 1.0]
    total = cost(features)
    assert total[stand] < total[squat], total
    unpriced = StandingCost(robot, CostWeights(not_standing=(0.0, 0.0)))(features)  # seen on the way up: 0.3-0.5
    assert unpriced[stand] > unpriced[squat], unpriced                              # m/s, 2-5 rad/s for seconds


def test_the_stance_width_term_prices_a_split_as_the_base_rises(env):
    from fallrec.training.planner.cost import TERMS

    robot = env.robot
    h = np.array([[robot.stage2_base_height, robot.stage3_base_height, robot.stage3_base_height]])
    f = SimpleNamespace(feet_apart=np.array([[0.42, 0.42, 0.12]]), base_height=h)
    excess = 0.42 - robot.stance_width_max
    np.testing.assert_allclose(TERMS["stance_width"](f, robot, None), [[0.0, excess, 0.0]])
    assert CostWeights().stance_width == (0.0, 0.0)   # off unless asked for


def test_sampling_improves_a_joint_target_objective(env):
    """Objective: the knees at 1.5 rad at the end of a short horizon. The nominal is always a candidate and
    the physics is deterministic, so rounds at one state never get worse; they must also get much better."""
    env.reset_envs(np.arange(2), posture="stand")
    knee = env.robot.knee_idx
    cost = lambda f: np.abs(f.q[:, -1, knee] - 1.5).sum(-1)  # noqa: E731
    # The plain sampler: no stuck-robot noise growth (this objective has no notion of standing).
    planner = PredictiveSampler(env, PlannerCfg(num_candidates=8, horizon_s=0.2, knot_spacing_s=0.1,
                                                replan_interval_s=0.02, noise_rad=0.3, stuck_noise_max=1.0),
                                cost=cost)
    state = env.state.copy()
    costs = []
    for _ in range(6):
        planner.label(iterations=1)
        costs.append(planner.last_cost.copy())
    assert np.array_equal(env.state, state)  # planning never touches the env's own state
    costs = np.array(costs)
    assert (np.diff(costs, axis=0) <= 1e-9).all()
    assert (costs[-1] < 0.5 * costs[0]).all(), costs
    # Executing the plan in the env moves the knees towards the target (the env applies what was planned).
    start_err = np.abs(env.snapshot.q[:, knee] - 1.5).sum(-1)
    for _ in range(10):
        env.step(torch.from_numpy(planner.act()))
    assert (np.abs(env.snapshot.q[:, knee] - 1.5).sum(-1) < 0.5 * start_err).all()


def test_the_first_steps_of_the_plan_are_what_the_env_simulates(env):
    """With randomization off the winning rollout predicts the env: same model, state, latency and forces."""
    env.reset_envs(np.arange(2), posture="supine")
    env.set_randomization(np.array([1]), action_latency=3)  # 15 ms: the env's queued targets fill in
    env.set_body_force(0, 1, np.array([0.0, 0.0, 20.0]))
    planner = PredictiveSampler(env, PlannerCfg(num_candidates=4, horizon_s=0.2, replan_interval_s=0.04))
    try:
        for k in range(planner.replan_steps):  # one plan, executed until the next replan is due
            env.step(torch.from_numpy(planner.act()))
            if k == 0:
                predicted = planner.best_states.copy()
            sub = (k + 1) * env.cfg.decimation - 1
            assert np.allclose(env.qpos, predicted[:, sub, env._qpos], atol=1e-3), k
    finally:
        env.set_randomization(np.array([1]), action_latency=0)
        env.set_body_force(0, 1, np.zeros(3))


def test_unstable_candidates_cost_infinity_and_never_win(env):
    """Robot 1's model explodes under any control: its candidates are discarded, it holds the default pose,
    and robot 0's plan (same rollout call) is unaffected."""
    env.reset_envs(np.arange(2), posture="stand")
    model = env.models[1]
    gain, bias = model.actuator_gainprm[:, 0].copy(), model.actuator_biasprm[:, 1].copy()
    model.actuator_gainprm[:, 0], model.actuator_biasprm[:, 1] = 1e9, -1e9
    model.actuator_forcerange[:] = [-1e9, 1e9]
    planner = PredictiveSampler(env, PlannerCfg(num_candidates=4, horizon_s=0.2))
    try:
        env.state[1, env._qvel] = 0.0
        env.state[1, env._qpos.start + 7:env._qpos.stop] += 0.5  # far from the default pose: a huge kick
        a = planner.label()
    finally:
        model.actuator_gainprm[:, 0], model.actuator_biasprm[:, 1] = gain, bias
        model.actuator_forcerange[:] = env.model.actuator_forcerange
    assert np.isfinite(a).all()
    assert planner.stats.unstable_rollouts >= 4 and planner.stats.fallbacks >= 1
    assert np.isinf(planner.last_cost[1]) and np.isfinite(planner.last_cost[0])
    assert np.allclose(a[1], 0.0)  # default pose = zero action
    assert np.allclose(planner.nominal[1], env.robot.default_pose)


def test_keep_best_handles_all_bad_robots(env):
    planner = PredictiveSampler(env, PlannerCfg(num_candidates=3))
    knots = np.arange(6, dtype=float)[:, None, None] * np.ones((6, planner.cfg.num_knots, env.num_actions))
    rows = np.repeat([0, 1], 3)
    planner._keep_best(np.arange(2), rows, knots, np.array([2.0, np.inf, 1.0, np.inf, np.inf, np.inf]))
    assert np.allclose(planner.nominal[0], 2.0)  # candidate 2, the cheapest finite one
    assert np.allclose(planner.nominal[1], env.robot.default_pose) and planner.stats.fallbacks == 1


def test_stuck_robots_explore_wider_until_they_improve(env):
    env.reset_envs(np.arange(2), posture="prone")
    planner = PredictiveSampler(env, PlannerCfg())
    ids = np.arange(2)
    planner.last_cost[:] = 1.0
    for _ in range(20):  # robot 0 stuck at cost 1, robot 1 improving 10 % per replan
        planner._update_noise_gain(ids, planner.last_cost * [1.0, 0.9])
        planner.last_cost *= [1.0, 0.9]
    assert planner.noise_gain[0] == planner.cfg.stuck_noise_max and planner.noise_gain[1] == 1.0
    counts, sigma = planner._search(ids)
    assert sigma[0] == pytest.approx(planner.cfg.stuck_noise_max * sigma[1])
    planner._update_noise_gain(ids, np.array([0.5, 0.01]))  # both better than before: back to normal
    assert (planner.noise_gain == 1.0).all()


def test_label_returns_policy_actions_for_the_asked_robots(env):
    env.reset_envs(np.arange(2), posture="prone")
    planner = PredictiveSampler(env, PlannerCfg(num_candidates=4, horizon_s=0.2))
    a = planner.label(np.array([1]))
    assert a.shape == (1, env.num_actions) and np.isfinite(a).all()
    assert np.abs(a).max() <= env.cfg.action.clip
    # The action reproduces the planned target through the env's own mapping.
    target = np.clip(env.robot.default_pose + env.cfg.action.scale * a[0], *env.robot.joint_range.T)
    assert np.allclose(target, planner._targets(planner.nominal[[1]], 0)[0])
    assert planner.plan_step[0] == -1  # robot 0 was not asked for


# ------------------------------------------------------------------------------------------------ standing


@pytest.mark.slow
def test_stands_up_from_every_fallen_posture_and_stays_up():
    env = quiet_env(len(FALLEN_POSTURES), seed=3)
    for i, p in enumerate(FALLEN_POSTURES):
        env.reset_envs(np.array([i]), posture=p)
    planner = PredictiveSampler(env, PlannerCfg(seed=3))
    steps = int(8.0 / env.step_dt)
    standing = np.zeros((env.num_envs, steps), bool)
    lowest_after_stand = np.full(env.num_envs, np.inf)
    try:
        for t in range(steps):
            env.step(torch.from_numpy(planner.act()))
            standing[:, t] = env.standing()
            stood = standing[:, :t + 1].any(1)
            lowest_after_stand[stood] = np.minimum(lowest_after_stand[stood], env.snapshot.base_height[stood])
    finally:
        planner.close()
        env.close()
    assert standing.any(1).all(), f"never stood: {np.array(FALLEN_POSTURES)[~standing.any(1)]}"
    assert (lowest_after_stand >= env.robot.stage2_base_height).all(), lowest_after_stand  # never fell again
    assert standing[:, -int(1.0 / env.step_dt):].all(), "not standing through the last second"


# ------------------------------------------------------------------------------------------------ integration


def test_fallrec_eval_has_a_planner_row_with_its_compute(tmp_path):
    import json

    from fallrec.training.eval.evaluate import main

    out = tmp_path / "eval.json"
    md = tmp_path / "eval.md"
    main(["--checkpoint", "planner", "hold", "--trials", "2", "--postures", "stand,supine", "--episode-s", "0.4",
          "--no-randomize", "--json", str(out), "--report", str(md)])
    planner, hold = json.loads(out.read_text())["checkpoints"]
    assert planner["name"] == "planner" and planner["kind"] == "planner"
    assert planner["per_posture"]["stand"]["success"]["mean"] == 100.0  # it does not knock a standing robot over
    c = planner["compute"]
    assert c["robots_per_step"] == 2 and c["control_ms_per_step"] > 0 and c["realtime_factor_per_robot"] > 0
    assert c["planner"]["replans"] > 0 and c["planner_cfg"]["num_candidates"] == PlannerCfg().num_candidates
    assert hold["compute"]["control_ms_per_step"] < c["control_ms_per_step"]  # a zero action is cheaper
    report = md.read_text()
    assert "| planner (predictive-sampling MPC (privileged)) |" in report.split("## Table III")[1].split("##")[0]
    assert "## Controller compute" in report and "| planner | 2 |" in report


def test_fallrec_eval_planner_set_changes_the_planners_config(tmp_path, capsys):
    import json

    from fallrec.training.eval.evaluate import main

    base = ["--trials", "2", "--postures", "stand,supine", "--episode-s", "0.2", "--no-randomize"]
    out, changed = tmp_path / "base.json", tmp_path / "changed.json"
    main(["--checkpoint", "planner", *base, "--json", str(out)])
    main(["--checkpoint", "planner", *base, "--planner-set", "hold_candidates=20", "--planner-set",
          "noise_scales=0.5,1", "--planner-set", "cost.stance_width=20,10", "--paired-with", str(out),
          "--json", str(changed)])  # same trials: it pairs
    row = json.loads(changed.read_text())["checkpoints"][0]
    assert row["name"] == "planner[hold_candidates=20, noise_scales=(0.5, 1.0), cost.stance_width=(20.0, 10.0)]"
    cfg = row["compute"]["planner_cfg"]
    assert cfg["hold_candidates"] == 20 and cfg["noise_scales"] == [0.5, 1.0]
    assert cfg["cost"]["stance_width"] == [20.0, 10.0] and cfg["cost"]["capture_point"] == [2.0, 4.0]
    assert cfg["num_candidates"] == PlannerCfg().num_candidates
    capsys.readouterr()
    for args, message in ((["--planner-set", "hold_candidates=0"], "hold_candidates must be >= 1"),
                          (["--planner-set", "hold_candidates=2.5"], "takes a whole number"),
                          (["--planner-set", "seed=3"], "FIELD one of"),
                          (["--planner-set", "hold_replan_interval_s=0.03"], "whole number of control steps"),
                          (["--planner-set", "cost.stance_width=-1,0"], "weights >= 0"),
                          (["--planner-set", "cost.bogus=1,1"], "FIELD one of")):
        with pytest.raises(SystemExit):
            main(["--checkpoint", "planner", *base, *args])
        assert message in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--checkpoint", "hold", *base, "--planner-set", "hold_candidates=20"])
    assert "pass --checkpoint planner" in capsys.readouterr().err


def test_viewer_planner_controller_reports_its_real_time_factor():
    from fallrec.app.sim_core import SimCore

    core = SimCore()
    try:
        core.set_start_pose("stand")
        core.set_controller("Planner")
        for _ in range(10):
            core.step()
        stats = core.frame().stats
        assert stats["planner_ms"] > 0 and np.isfinite(stats["planner_rtf"]) and stats["planner_rtf"] > 0
        assert core.height_true > core.robot.stand_base_height
        core.set_controller("Hold pose")
        assert "planner_rtf" not in core.frame().stats
    finally:
        core.close()


def test_a_slow_controller_slows_the_sim_loop_down_instead_of_bursting():
    """Each step costs 3 control steps of wall time: advance() must return after about one frame's worth,
    not run the whole owed backlog (0.1 s = 5 steps) between two frames."""
    import time

    from fallrec.app.sim_loop import SimLoop

    class SlowCore:
        class env:  # noqa: N801
            step_dt = 0.02

        def step(self):
            time.sleep(0.06)

    loop = SimLoop(SlowCore())
    loop.set_paused(False)
    t0 = time.perf_counter()
    n = loop.advance(1.0)
    assert n == 1 and time.perf_counter() - t0 < 0.1
    assert loop._budget <= SlowCore.env.step_dt


def test_the_label_benchmark_measures_a_repeat_labels_disagreement():
    lab = label_cost(PlannerCfg(num_candidates=8, horizon_s=0.2, label_iterations=1, seed=0), 4, 0, 1)
    assert lab["finite"] and lab["robots"] == 4
    assert lab["repeat_mse"] > 0 and lab["across_states_var"] > 0  # sampling: a second label is another draw
