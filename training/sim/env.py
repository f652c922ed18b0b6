"""The fall-recovery environment: N robots stepped together by `mujoco.rollout`, read top to bottom.

    step(a): targets -> per-substep control (action latency, assist force) -> one rollout call for all
             robots and substeps (C level, all threads) -> snapshot -> delayed observations -> rewards ->
             curricula, pushes, resets of finished or unstable robots.

Implements rsl-rl-lib's VecEnv with TensorDict observations: "policy" (15-step proprio history), "critic"
(privileged state) and "height" (true base height, the height estimator's label).
"""

from __future__ import annotations

import mujoco
import numpy as np
import torch
from mujoco import rollout
from rsl_rl.env import VecEnv
from tensordict import TensorDict

from .config import PROPRIO_DIM, EnvCfg, TerrainCfg
from .curriculum import (
    AssistForceCurriculum,
    PostureCurriculum,
    ReverseCurriculum,
    StuckReplay,
    SuccessWindow,
    TrainingSchedule,
    VelocityCurriculum,
)
from .latency import ActionDelay, ObservationDelay
from .randomization import PARAM_NAMES, ModelWriter, PhysicalParams, sample_params
from .resets import POSTURES, GetupBank, PoseBank
from .rewards import (
    GROUP_GETUP_STAGES,
    REWARD_TERMS,
    AdaptiveSigma,
    RewardInputs,
    getup_stage_of,
    phi,
    stability_errors,
)
from .robot import load_robot
from .rotations import quat_rotate, rotate_free_pose
from .snapshot import SensorLayout, Snapshot, proprio_frame
from .trials import StandCriteria

FLAT_GROUND = TerrainCfg(slope_fraction=0.0)


class FallRecoveryEnv(VecEnv):
    def __init__(self, cfg: EnvCfg | None = None, num_envs: int = 1024, seed: int = 0, device: str = "cpu"):
        self.cfg = cfg = cfg or EnvCfg()
        cfg.validate()
        self.num_envs, self.device = num_envs, torch.device(device)
        self.rng = np.random.default_rng(seed)
        self.robot = robot = load_robot(cfg.robot)
        self.criteria = StandCriteria.from_robot(robot)  # the success rule's standing / fallen (trials.py)
        self.model = robot.load_model()
        self.num_actions = robot.num_joints
        self.substep_dt = float(self.model.opt.timestep)
        self.step_dt = self.substep_dt * cfg.decimation
        self.max_episode_length = int(round(cfg.episode_s / self.step_dt))
        self.robot_weight = float(self.model.body_subtreemass[1] * -self.model.opt.gravity[2])

        # Physics: one model per robot (randomized), one MjData per thread, one persistent thread pool.
        self.models = [self.model.__copy__() for _ in range(num_envs)]
        self._datas = [mujoco.MjData(self.model) for _ in range(cfg.nthread)]
        self._rollout = rollout.Rollout(nthread=cfg.nthread)
        self._state_spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        self._control_spec = mujoco.mjtState.mjSTATE_CTRL | mujoco.mjtState.mjSTATE_XFRC_APPLIED
        nstate = mujoco.mj_stateSize(self.model, self._state_spec)
        self._qpos = slice(1, 1 + self.model.nq)  # full-physics state = [time, qpos, qvel, act, ...]
        self._qvel = slice(1 + self.model.nq, 1 + self.model.nq + self.model.nv)
        self.state = np.zeros((num_envs, nstate))
        self._out_state = np.zeros((num_envs, cfg.decimation, nstate))
        self._out_sensors = np.zeros((num_envs, cfg.decimation, self.model.nsensordata))
        self._control = np.zeros((num_envs, cfg.decimation, mujoco.mj_stateSize(self.model, self._control_spec)))
        self.body_force = np.zeros((num_envs, self.model.nbody, 6))  # user forces (viewer drag), world frame
        self._base_body = self.model.body(robot.base_body).id

        self.layout = SensorLayout(self.model, robot.joint_names)
        self.params = PhysicalParams.nominal(num_envs, float(self.model.geom_friction[0, 0]))
        self._writer = ModelWriter(self.model, robot.base_body)
        self.pose_bank = PoseBank.load_or_build(robot, self.model, cfg.resets, cfg.nthread)
        g = cfg.getup_starts
        self.getup_bank = GetupBank.load(g.path or GetupBank.default_path(robot), self.model, robot.name) \
            if g.fraction > 0 else None
        self.action_delay = ActionDelay(num_envs, self.num_actions, cfg.decimation)
        self.obs_delay = ObservationDelay(num_envs, self.layout.proprio_end, 2 * cfg.decimation + 1)

        # Per-robot buffers.
        # Observation history as a doubled ring: frame k lives at slots k and k + H, so the ordered window
        # (oldest first) is always the contiguous view [pos + 1, pos + 1 + H) and nothing is shifted per step.
        self._ring = np.zeros((num_envs, 2 * cfg.history, PROPRIO_DIM), dtype=np.float32)
        self._ring_pos = 0
        self.actions = np.zeros((num_envs, self.num_actions))
        self.prev_actions = np.zeros_like(self.actions)
        self.prev_actions2 = np.zeros_like(self.actions)
        self.episode_length_buf = torch.zeros(num_envs, dtype=torch.long)
        self.posture_id = np.zeros(num_envs, dtype=np.int64)
        self.getup_stage = np.ones(num_envs, dtype=np.int64)  # 1-3 (rewards.getup_stage_of)
        self.has_stood = np.zeros(num_envs, dtype=bool)  # reached standing during this episode
        self.next_push_step = np.zeros(num_envs, dtype=np.int64)
        self._term_sums = np.zeros((num_envs, len(REWARD_TERMS)))
        self._prev_dq = np.zeros((num_envs, self.num_actions))
        self._prev_feet = np.zeros((num_envs, 2, 2))  # horizontal foot positions of the last policy step
        self.ground_normal = np.tile([0.0, 0.0, 1.0], (num_envs, 1))
        self.recovery_offset = np.zeros(num_envs)  # s of recovery already done at the start (getup starts)
        self.start_qpos = np.zeros((num_envs, self.model.nq))  # start pose on flat ground (before any tilt)
        self.replayed = np.zeros(num_envs, dtype=bool)  # this episode replays a stuck start
        self._step_count = 0

        # Curricula and the adaptive tracking factor.
        c = cfg.curriculum
        self.posture_curriculum = PostureCurriculum(cfg.resets.postures, 0.5 * robot.nominal_base_height,
                                                    c.posture_height_ema, c.posture_curriculum)
        self.success_window = SuccessWindow(c.window_episodes)
        self.assist = AssistForceCurriculum(c)
        self.velocity_curriculum = VelocityCurriculum(c)
        self.schedule = TrainingSchedule(c)
        self.reverse_curriculum = ReverseCurriculum(cfg.getup_starts)
        self.stuck_replay = StuckReplay(cfg.stuck_replay)
        self.sigma = AdaptiveSigma(cfg.rewards.sigma_ema_rate, cfg.rewards.sigma_min_fraction,
                                   cfg.rewards.adaptive_sigma)
        self._term_weight = np.array([cfg.rewards.term_weight_overrides.get(t.name, t.weight) for t in REWARD_TERMS])
        self._motion_positive_weight = float(sum(
            w for t, w in zip(REWARD_TERMS, self._term_weight, strict=True) if t.group == "motion" and w > 0))
        unknown = set(cfg.rewards.term_weight_overrides) - {t.name for t in REWARD_TERMS}
        if unknown:
            raise ValueError(f"unknown reward terms in term_weight_overrides: {sorted(unknown)}")
        self.unstable_count = 0
        # posture_id indexes this: the curriculum's postures first, then the remaining ones.
        # "getup": a start along a recorded get-up (GetupStartCfg), not a posture of the pose bank.
        self.posture_order = cfg.resets.postures + tuple(p for p in POSTURES if p not in cfg.resets.postures) \
            + ("getup",)
        self._getup_id = len(self.posture_order) - 1
        # Starts with no fall to recover from: phi(t) does not pace them (see recovery_time).
        self._upright_start_ids = np.array([self.posture_order.index(p) for p in ("stand", "crouch")])
        # The unassisted probe: a fixed slice of robots (the last ones) that always runs the real task - fallen
        # starts from the pose bank, no assist, flat ground, full randomization, no training pushes - so training
        # shows the success that evaluation will measure (`Episode/unassisted_success`).
        self.probe = np.arange(num_envs) >= num_envs - int(round(cfg.probe_fraction * num_envs))

        self.reset_envs(np.arange(num_envs))
        self._extras: dict = {}

    # ------------------------------------------------------------------------------------------ VecEnv API

    def get_observations(self) -> TensorDict:
        return TensorDict({
            "policy": torch.from_numpy(self.history.reshape(self.num_envs, -1).copy()),  # not a view of the ring
            "critic": torch.from_numpy(self._critic_obs().astype(np.float32)),
            "height": torch.from_numpy(self.snapshot.base_height[:, None].astype(np.float32)),
        }, batch_size=[self.num_envs], device=self.device)

    def step(self, actions: torch.Tensor) -> tuple[TensorDict, torch.Tensor, torch.Tensor, dict]:
        a = actions.detach().to("cpu", torch.float64).numpy()
        a = np.clip(np.nan_to_num(a, nan=0.0, posinf=0.0, neginf=0.0), -self.cfg.action.clip, self.cfg.action.clip)
        self.prev_actions2[:], self.prev_actions[:], self.actions[:] = self.prev_actions, self.actions, a

        time_before = self.state[:, 0].copy()
        self._simulate(self.action_delay.push(self._joint_targets(a)))
        unstable = self._find_unstable(time_before)
        s = self.snapshot = self._snapshot(self._out_sensors[:, -1])
        self._append_observation(self.obs_delay.push(self._out_sensors[:, :, :self.layout.proprio_end]))
        self.getup_stage = getup_stage_of(s.base_height, self.robot)
        reward = self._reward(s)
        reward[unstable] = 0.0

        self.episode_length_buf += 1
        self._step_count += 1
        time_outs = self.episode_length_buf.numpy() >= self.max_episode_length
        fell = self._fell_after_standing(s) & ~unstable
        reward[fell] -= self.cfg.termination.fall_penalty
        dones = time_outs | unstable | fell
        self._apply_pushes()
        self._extras = {"time_outs": torch.from_numpy(time_outs & ~unstable), "log": self._curriculum_log()}
        if dones.any():
            ids = np.flatnonzero(dones)
            self._finish_episodes(ids, unstable[ids], fell[ids])
            self.reset_envs(ids)
        return (self.get_observations(), torch.from_numpy(reward.astype(np.float32)),
                torch.from_numpy(dones), self._extras)

    # ------------------------------------------------------------------------------------- stepping parts

    def _joint_targets(self, a: np.ndarray) -> np.ndarray:
        base = self.robot.default_pose if self.cfg.action.mode == "default_offset" else self.snapshot.q
        rng = self.robot.joint_range
        return np.clip(base + self.cfg.action.scale * a, rng[:, 0], rng[:, 1])

    def _simulate(self, substep_targets: np.ndarray) -> None:
        """One rollout call: every robot, `decimation` substeps, PD inside MuJoCo's actuators (eq. 6)."""
        nu = self.model.nu
        self._control[:, :, :nu] = substep_targets
        forces = self.body_force.copy()
        # The assist force pulls the head up (a force on the base body plus the torque of its lever arm), so it
        # also rights a lying torso instead of only floating an upright one.
        lift = self.assist.force(self.snapshot.uprightness, self.robot_weight, self.assist_fraction)
        lift[self.probe] = 0.0
        arm = self.snapshot.head_pos - self.snapshot.base_pos
        forces[:, self._base_body, 2] += lift
        forces[:, self._base_body, 3:] += np.cross(arm, np.column_stack([0 * lift, 0 * lift, lift]))
        self._control[:, :, nu:] = forces.reshape(self.num_envs, 1, -1)
        self._rollout.rollout(self.models, self._datas, self.state, self._control,
                              control_spec=self._control_spec, nstep=self.cfg.decimation,
                              state=self._out_state, sensordata=self._out_sensors, skip_checks=True)
        self.state[:] = self._out_state[:, -1]

    def _find_unstable(self, time_before: np.ndarray) -> np.ndarray:
        """Non-finite or exploding robots: sanitized here, reset at the end of the step, counted.

        MuJoCo itself resets a robot whose qpos/qvel/qacc goes bad (its "simulation is unstable" warning),
        which also resets its clock: a clock that did not advance by the whole step flags that robot.
        """
        advanced = self.state[:, 0] - time_before
        bad = ~(advanced > (self.cfg.decimation - 0.5) * self.substep_dt)
        bad |= ~np.isfinite(self.state).all(1) | ~np.isfinite(self._out_sensors).all((1, 2))
        bad |= (np.abs(self.state[:, self._qvel]) > self.cfg.unstable_qvel).any(1)
        if bad.any():
            self.unstable_count += int(bad.sum())
            self._out_sensors[bad] = self._stand_sensors
            self.state[bad] = self._stand_state
        return bad

    def _snapshot(self, sensors: np.ndarray) -> Snapshot:
        return Snapshot.from_sensors(sensors, self.layout, self.ground_normal)

    def _proprio(self, sensors: np.ndarray, actions: np.ndarray) -> np.ndarray:
        return proprio_frame(sensors, self.layout, self.robot.default_pose, actions)

    @property
    def history(self) -> np.ndarray:
        """(N, H, 36) proprioception history, oldest first (a view)."""
        return self._ring[:, self._ring_pos + 1:self._ring_pos + 1 + self.cfg.history]

    def _append_observation(self, delayed_sensors: np.ndarray) -> None:
        h = self.cfg.history
        self._ring_pos = (self._ring_pos + 1) % h
        frame = self._proprio(delayed_sensors, self.actions)
        self._ring[:, self._ring_pos] = frame
        self._ring[:, self._ring_pos + h] = frame

    def _critic_obs(self) -> np.ndarray:
        s = self.snapshot
        inv = s.base_quat * np.array([1.0, -1.0, -1.0, -1.0])  # world -> body
        true_proprio = np.concatenate([s.q - self.robot.default_pose, s.dq, self.actions, s.gyro,
                                       s.proj_gravity], axis=1)
        return np.concatenate([
            true_proprio, s.base_height[:, None], quat_rotate(inv, s.base_linvel), s.contacts,
            self.params.privileged(), quat_rotate(inv, self.ground_normal),
            np.where(self.probe, 0.0, self.assist_fraction)[:, None],
            (self.episode_length_buf.numpy() * self.step_dt)[:, None], np.eye(3)[self.getup_stage - 1],
        ], axis=1)

    def _reward(self, s: Snapshot) -> np.ndarray:
        cfg = self.cfg.rewards
        joint_acc = (s.dq - self._prev_dq) / self.step_dt
        self._prev_dq = s.dq.copy()
        feet = np.stack([s.left_foot_pos[:, :2], s.right_foot_pos[:, :2]], 1)
        foot_velocity = (feet - self._prev_feet) / self.step_dt
        self._prev_feet = feet
        errors = stability_errors(s, self.robot)
        self.sigma.update(errors, self.getup_stage == 3)
        vc = self.velocity_curriculum
        inputs = RewardInputs(
            s=s, robot=self.robot, action=self.actions, prev_action=self.prev_actions,
            prev_action2=self.prev_actions2, joint_acc=joint_acc,
            joint_velocity_limit=vc.limit(self.robot.velocity_limit_safe, self.robot.velocity_limit_loose),
            base_velocity_limit=vc.limit(self.robot.base_velocity_limit_safe, self.robot.base_velocity_limit_loose),
            sigma=self.sigma.sigma, errors=errors, getup_stage=self.getup_stage,
            foot_velocity=foot_velocity)
        group_scale = {
            "posture": cfg.posture_weight, "regularization": cfg.regularization_weight,
            "motion": cfg.motion_weight / (self._motion_positive_weight if cfg.normalize_motion else 1.0),
            "stability": cfg.stability_weight * (phi(self.recovery_time, cfg.t_target_s) if cfg.use_phi else 1.0),
        }
        active = {g: np.isin(self.getup_stage, stages) for g, stages in GROUP_GETUP_STAGES.items()}
        terms = np.empty((self.num_envs, len(REWARD_TERMS)))
        for k, term in enumerate(REWARD_TERMS):
            terms[:, k] = np.where(active[term.group], group_scale[term.group] * self._term_weight[k] * term.fn(inputs),
                                   0.0)
        if cfg.scale_by_dt:
            terms *= self.step_dt
        self._term_sums += terms
        return terms.sum(1)

    @property
    def episode_time(self) -> np.ndarray:
        """Seconds since the episode began."""
        return self.episode_length_buf.numpy() * self.step_dt

    @property
    def recovery_time(self) -> np.ndarray:
        """phi(t)'s t: time since the recovery began. A robot that starts standing or crouched on its feet has no
        fall to recover from, so its t is 0 and phi = 1 (eq. 11's t <= 0 branch); otherwise its stability reward
        would be negative for 2 s and it would be paid to stay below stage III first (measured on crouched
        starts: returns below zero, 8 % standing). A start along a recorded get-up continues that get-up's clock."""
        return np.where(np.isin(self.posture_id, self._upright_start_ids), 0.0,
                        self.episode_time + self.recovery_offset)

    @property
    def assist_fraction(self) -> float:
        """Assist force now (fraction of body weight): the success-gated level, capped by the training schedule."""
        return min(self.assist.fraction, self.schedule.assist_cap)

    def _apply_pushes(self) -> None:
        r = self.cfg.randomization
        if not r.enabled or r.push_mps is None:
            return
        due = (self.episode_length_buf.numpy() >= self.next_push_step) & ~self.probe
        if due.any():
            ids = np.flatnonzero(due)
            angle = self.rng.uniform(-np.pi, np.pi, len(ids))
            speed = self.rng.uniform(0, r.push_mps * self.schedule.randomization_scale, len(ids))
            self.push(ids, np.column_stack([np.cos(angle), np.sin(angle)]) * speed[:, None])
            self.next_push_step[ids] += self._push_interval_steps(len(ids))

    def _push_interval_steps(self, n: int) -> np.ndarray:
        lo, hi = self.cfg.randomization.push_interval_s
        return np.rint(self.rng.uniform(lo, hi, n) / self.step_dt).astype(np.int64)

    # ------------------------------------------------------------------------------ episodes and resets

    def standing(self, s: Snapshot | None = None) -> np.ndarray:
        s = s or self.snapshot
        return self.criteria.standing(s.base_height, s.uprightness)

    def _fell_after_standing(self, s: Snapshot) -> np.ndarray:
        """Robots that stood during this episode and are back below the training cut (TerminationCfg): failed
        (the paper's success means standing *without subsequently falling*), so the episode ends there, terminal
        (no bootstrap). Why: left to lie out a 6 s episode, fallen robots fill the batch with samples in which no
        action matters, and PPO drifts a standing policy to the ground (docs/history.md, "The learner:
        why PPO dropped standing robots")."""
        self.has_stood |= self.standing(s)
        t = self.cfg.termination
        if not t.fall_after_stand:
            return np.zeros(self.num_envs, dtype=bool)
        return self.has_stood & (s.base_height < t.cut_base_height)

    def _finish_episodes(self, ids: np.ndarray, unstable: np.ndarray, fell: np.ndarray) -> None:
        s = self.snapshot
        success = self.standing()[ids] & ~unstable
        probe = self.probe[ids]
        fallen = np.flatnonzero((self.posture_id[ids] < len(self.cfg.resets.postures)) & ~probe)
        if len(fallen):
            self.posture_curriculum.update(self.posture_id[ids][fallen], s.base_height[ids][fallen])
        rate = self.success_window.add(success[~probe])  # the probe must not move the curricula
        self._record_stuck(ids, unstable)
        getup = (self.posture_id[ids] == self._getup_id) & ~probe
        if getup.any():
            self.reverse_curriculum.update(success[getup])
        if rate is not None and rate > self.cfg.curriculum.success_threshold:
            self.assist.advance()
            self.velocity_curriculum.advance()
        log = self._extras["log"]
        seconds = np.maximum(self.episode_length_buf.numpy()[ids] * self.step_dt, self.step_dt)
        for k, term in enumerate(REWARD_TERMS):
            log[f"Episode_Reward/{term.name}"] = torch.from_numpy(self._term_sums[ids, k] / seconds)
        log["Episode/success"] = torch.from_numpy(success[~probe].astype(np.float32))
        if probe.any():
            log["Episode/unassisted_success"] = torch.from_numpy(success[probe].astype(np.float32))
        log["Episode/final_base_height"] = torch.from_numpy(s.base_height[ids])
        log["Episode/unstable"] = torch.from_numpy(unstable.astype(np.float32))
        log["Episode/fell_after_standing"] = torch.from_numpy(fell.astype(np.float32))
        replayed = self.replayed[ids]
        if replayed.any():
            log["Episode/stuck_replay_success"] = torch.from_numpy(success[replayed].astype(np.float32))
        self._extras["success"] = success

    def _record_stuck(self, ids: np.ndarray, unstable: np.ndarray) -> None:
        """Keep the starts of finished episodes that began fallen on flat ground (with `record_slopes`, also on a
        slope whose friction lets a foot rest, mu >= tan slope) and never stood (StuckReplay).
        Only after the first episode length: until then an episode may have begun part-way (a fresh run's
        random initial episode time) and had no full chance to stand. A replayed start is not recorded again:
        each record gets the same number of replays on average whether the policy solves it or not, so starts
        that cannot be solved do not multiply and crowd out the rest."""
        if self.cfg.stuck_replay.fraction <= 0 or self._step_count <= self.max_episode_length:
            return
        slope = self.params.slope[ids]
        ground = slope == 0.0
        if self.cfg.stuck_replay.record_slopes:
            ground |= self.params.friction[ids] >= np.tan(slope)
        stuck = ids[(self.posture_id[ids] < len(self.cfg.resets.postures)) & ~self.has_stood[ids] & ~unstable
                    & ground & ~self.replayed[ids]]
        if len(stuck):
            self.stuck_replay.add(qpos=self.start_qpos[stuck], posture_id=self.posture_id[stuck],
                                  **{name: getattr(self.params, name)[stuck] for name in PARAM_NAMES})

    def _curriculum_log(self) -> dict:
        log = {
            "Curriculum/assist_force_fraction": self.assist_fraction,
            "Curriculum/randomization_scale": self.schedule.randomization_scale,
            "Curriculum/velocity_level": self.velocity_curriculum.level,
            "Curriculum/window_success_rate": self.success_window.last_rate,
            "Env/unstable_resets_total": float(self.unstable_count),
        }
        if self.cfg.stuck_replay.fraction > 0:
            log["Curriculum/stuck_replay_records"] = float(self.stuck_replay.size)
            log["Curriculum/stuck_starts_total"] = float(self.stuck_replay.added)
        if self.getup_bank is not None:
            log["Curriculum/getup_depth"] = self.reverse_curriculum.depth
            log["Curriculum/getup_window_success_rate"] = self.reverse_curriculum.window.last_rate
        for name, p in zip(self.posture_curriculum.postures, self.posture_curriculum.probabilities(), strict=True):
            log[f"Curriculum/posture_prob/{name}"] = float(p)
        for name, sig in self.sigma.sigma.items():
            log[f"Curriculum/sigma/{name}"] = sig
        return log

    def _sample_postures(self, n: int) -> np.ndarray:
        r = self.cfg.resets
        fallen = self.rng.choice(len(r.postures), n, p=self.posture_curriculum.probabilities())
        # One uniform draw splits into [arbitrary | stand | crouch | getup | fallen (by the curriculum)].
        extra = ("arbitrary", "stand", "crouch", "getup")
        edges = np.cumsum([r.arbitrary_fraction, r.stand_fraction, r.crouch_fraction,
                           self.cfg.getup_starts.fraction])
        slot = np.searchsorted(edges, self.rng.random(n), side="right")
        names = np.array(r.postures + extra)
        return names[np.where(slot < len(extra), len(r.postures) + slot, fallen)]

    def reset_envs(self, ids: np.ndarray, posture: str | None = None) -> None:
        """New episode for robots `ids`: new randomization, terrain and a start pose from the pose bank."""
        ids = np.asarray(ids, dtype=np.int64)
        if posture is not None and posture not in POSTURES:
            raise ValueError(f"unknown posture {posture!r}; known: {', '.join(POSTURES)}")
        probe = self.probe[ids]
        if posture:
            names = np.full(len(ids), posture)
        else:
            names = self._sample_postures(len(ids))
            names[probe] = self.rng.choice(self.cfg.resets.postures, int(probe.sum()))
        friction = float(self.model.geom_friction[0, 0])
        r, dt = self.cfg.randomization, self.substep_dt
        sample_params(self.params, ids[~probe], r, self.cfg.terrain, self.rng, dt,
                      self.schedule.randomization_scale, friction)
        sample_params(self.params, ids[probe], r, FLAT_GROUND, self.rng, dt, 1.0, friction)
        replay = np.zeros(len(ids), dtype=bool)
        if not posture:
            fallen = ~probe & np.isin(names, self.cfg.resets.postures)
            replay[fallen] = self.stuck_replay.choose(self.rng, int(fallen.sum()))
        if replay.any():
            record = self.stuck_replay.sample(self.rng, int(replay.sum()))
            for name in PARAM_NAMES:
                getattr(self.params, name)[ids[replay]] = record[name]
            names[replay] = np.array(self.posture_order)[record["posture_id"]]
        self.replayed[ids] = replay
        self.ground_normal[ids] = self.params.ground_normal(ids)
        for i in ids:
            self._writer.write(self.models[i], self.params, int(i))
        getup = names == "getup"
        qpos = np.zeros((len(ids), self.model.nq))
        qvel = np.zeros((len(ids), self.model.nv))
        for k in np.flatnonzero(~getup & ~replay):
            qpos[k] = self.pose_bank.sample(str(names[k]), self.rng)
        if replay.any():
            qpos[replay] = record["qpos"]
        self.recovery_offset[ids] = 0.0
        if getup.any():
            qpos[getup], qvel[getup], self.recovery_offset[ids[getup]] = self.getup_bank.sample(
                self.rng, self.reverse_curriculum.depth, int(getup.sum()))
        self.start_qpos[ids] = qpos
        self._place_on_ground(ids, qpos, qvel)
        self.posture_id[ids] = [self.posture_order.index(str(n)) for n in names]
        self._start_episode(ids)

    def _place_on_ground(self, ids: np.ndarray, qpos: np.ndarray, qvel: np.ndarray | None = None) -> None:
        """Rotate flat-ground poses (and velocities) onto each robot's tilted ground (planes pass through the
        origin). A free joint's linear velocity is in the world frame and turns with the pose; its angular
        velocity is in the body frame and does not."""
        rot = self.params.ground_quat(ids)
        self.state[ids] = 0.0
        self.state[ids, self._qpos] = rotate_free_pose(qpos, rot)
        if qvel is not None:
            qvel = np.array(qvel, dtype=np.float64)
            qvel[:, :3] = quat_rotate(rot, qvel[:, :3])
            self.state[ids, self._qvel] = qvel

    def _start_episode(self, ids: np.ndarray) -> None:
        """Fill every per-episode buffer of `ids` from their current state (one forward pass each)."""
        sensors = self._sensors_at_rest(ids)
        self._out_sensors[ids] = sensors[:, None]
        s = self._snapshot(self._out_sensors[:, -1])
        q = s.q[ids]
        start_action = (q - self.robot.default_pose) / self.cfg.action.scale \
            if self.cfg.action.mode == "default_offset" else np.zeros_like(q)
        self.actions[ids] = self.prev_actions[ids] = self.prev_actions2[ids] = start_action
        self.action_delay.reset(ids, self._joint_targets(start_action) if self.cfg.action.mode == "default_offset"
                                else q, self.params.action_latency[ids])
        self.obs_delay.reset(ids, sensors[:, :self.layout.proprio_end], self.params.obs_latency[ids])
        self._prev_dq[ids] = s.dq[ids]
        self._prev_feet[ids] = np.stack([s.left_foot_pos[ids, :2], s.right_foot_pos[ids, :2]], 1)
        self._ring[ids] = self._proprio(sensors, start_action)[:, None, :]
        self.episode_length_buf[torch.from_numpy(ids)] = 0
        self.next_push_step[ids] = self._push_interval_steps(len(ids))
        self._term_sums[ids] = 0.0
        self.body_force[ids] = 0.0
        self.snapshot = s
        self.getup_stage = getup_stage_of(s.base_height, self.robot)
        self.has_stood[ids] = False

    def _sensors_at_rest(self, ids: np.ndarray) -> np.ndarray:
        """Sensor readings of robots `ids` at their current state (MuJoCo forward, once per reset)."""
        data = self._datas[0]
        out = np.empty((len(ids), self.model.nsensordata))
        for k, i in enumerate(ids):
            mujoco.mj_setState(self.models[i], data, self.state[i], self._state_spec)
            mujoco.mj_forward(self.models[i], data)
            out[k] = data.sensordata
        return out

    @property
    def _stand_state(self) -> np.ndarray:
        st = np.zeros(self.state.shape[1])
        st[self._qpos] = self.pose_bank.poses["stand"][0]
        return st

    @property
    def _stand_sensors(self) -> np.ndarray:
        data = self._datas[0]
        mujoco.mj_setState(self.model, data, self._stand_state, self._state_spec)
        mujoco.mj_forward(self.model, data)
        return data.sensordata.copy()

    # ------------------------------------------------------------------ interactive hooks (viewer, eval)

    @property
    def qpos(self) -> np.ndarray:
        return self.state[:, self._qpos]

    @property
    def qvel(self) -> np.ndarray:
        return self.state[:, self._qvel]

    def set_pose(self, i: int, qpos: np.ndarray, qvel: np.ndarray | None = None) -> None:
        """Place robot i in an arbitrary state (world frame) and restart its episode from there."""
        qpos = np.asarray(qpos, dtype=np.float64)
        if qpos.shape != (self.model.nq,) or not np.isfinite(qpos).all():
            raise ValueError(f"qpos must be {self.model.nq} finite numbers")
        qpos = qpos.copy()
        qpos[3:7] /= np.linalg.norm(qpos[3:7]) or 1.0
        self.state[i] = 0.0
        self.state[i, self._qpos] = qpos
        if qvel is not None:
            self.state[i, self._qvel] = qvel
        self._start_episode(np.array([i]))

    def push(self, ids: np.ndarray, dv_xy: np.ndarray) -> None:
        """Add a horizontal velocity change (m/s) to the base of robots `ids`."""
        self.state[ids, self._qvel.start:self._qvel.start + 2] += dv_xy

    def set_body_force(self, i: int, body_id: int, force_xyz: np.ndarray, torque_xyz=(0.0, 0.0, 0.0)) -> None:
        """Persistent world-frame force (and torque) on one body of robot i, e.g. the viewer's drag spring."""
        self.body_force[i, body_id, :3] = force_xyz
        self.body_force[i, body_id, 3:] = torque_xyz

    def set_terrain(self, ids: np.ndarray, slope_deg: float, heading_deg: float = 0.0) -> None:
        """Tilt the ground of robots `ids` (the robot itself is not moved; place it with set_pose or a reset)."""
        ids = np.atleast_1d(np.asarray(ids, dtype=np.int64))
        if not 0.0 <= slope_deg <= 45.0:
            raise ValueError(f"slope must lie in [0, 45] degrees, got {slope_deg}")
        self.params.slope[ids] = np.deg2rad(slope_deg)
        self.params.heading[ids] = np.deg2rad(heading_deg)
        self.ground_normal[ids] = self.params.ground_normal(ids)
        for i in ids:
            self._writer.write(self.models[i], self.params, int(i))

    def set_randomization(self, ids: np.ndarray, **values: float) -> None:
        """Set physical parameters (names of PhysicalParams) of robots `ids` directly; applied at once."""
        ids = np.atleast_1d(np.asarray(ids, dtype=np.int64))
        for name, v in values.items():
            if not hasattr(self.params, name):
                raise ValueError(f"unknown parameter {name!r}")
            getattr(self.params, name)[ids] = v
        self.action_delay.delay[ids] = self.params.action_latency[ids]
        self.obs_delay.delay[ids] = self.params.obs_latency[ids]
        self.ground_normal[ids] = self.params.ground_normal(ids)
        for i in ids:
            self._writer.write(self.models[i], self.params, int(i))

    # ----------------------------------------------------------------------------------- checkpointing

    def state_dict(self) -> dict:
        """Everything a resumed training run needs to continue the same curricula and random stream: the
        generator, the curricula, the adaptive sigma, the schedule's iteration and the unstable counter. The
        robots themselves restart their episodes on resume (at most one episode per robot is lost)."""
        return {
            "rng": self.rng.bit_generator.state,
            "posture_mean_height": self.posture_curriculum.mean_height.copy(),
            "success_window": self.success_window.state_dict(),
            "assist_fraction": self.assist.fraction,
            "velocity_level": self.velocity_curriculum.level,
            "sigma": self.sigma.state_dict(),
            "schedule_iteration": self.schedule.iteration,
            "unstable_count": self.unstable_count,
            "reverse_curriculum": self.reverse_curriculum.state_dict(),
            "stuck_replay": self.stuck_replay.state_dict(),
        }

    def load_state_dict(self, state: dict) -> None:
        self.rng.bit_generator.state = state["rng"]
        self.posture_curriculum.mean_height[:] = state["posture_mean_height"]
        self.success_window.load_state_dict(state["success_window"])
        self.assist.fraction = state["assist_fraction"]
        self.velocity_curriculum.level = state["velocity_level"]
        self.sigma.load_state_dict(state["sigma"])
        self.schedule.iteration = state["schedule_iteration"]
        self.unstable_count = state["unstable_count"]
        if "reverse_curriculum" in state:  # absent in checkpoints from before getup starts
            self.reverse_curriculum.load_state_dict(state["reverse_curriculum"])
        if "stuck_replay" in state:  # absent in checkpoints from before stuck replay
            saved = state["stuck_replay"]
            # The stuck-end-replay runs also kept each record's end pose; nothing replays from it any more.
            saved = {**saved, "records": {k: v for k, v in saved["records"].items() if k != "end_qpos"}}
            self.stuck_replay.load_state_dict(saved)

    def close(self) -> None:
        self._rollout.close()
