"""The three curricula of Section IV-C, each a small object updated from finished episodes."""

from __future__ import annotations

import numpy as np

from .config import CurriculumCfg, GetupStartCfg, StuckReplayCfg


class PostureCurriculum:
    """Eq. 12: sample fallen posture i with p_i = (1/h_i) / sum_j (1/h_j), h_i the running mean standing
    (end-of-episode base) height of episodes started from posture i. Harder postures stand lower, so they
    are drawn more often; as heights equalize the distribution becomes uniform."""

    def __init__(self, postures: tuple[str, ...], initial_height: float, ema: float, enabled: bool):
        self.postures, self.ema, self.enabled = postures, ema, enabled
        self.mean_height = np.full(len(postures), initial_height)

    def probabilities(self) -> np.ndarray:
        if not self.enabled:
            return np.full(len(self.postures), 1.0 / len(self.postures))
        inv = 1.0 / np.maximum(self.mean_height, 1e-3)
        return inv / inv.sum()

    def update(self, posture_idx: np.ndarray, end_height: np.ndarray) -> None:
        for i, h in zip(posture_idx, end_height, strict=True):  # only finished episodes: a few per step
            self.mean_height[i] += self.ema * (h - self.mean_height[i])


class SuccessWindow:
    """Counts successes of finished episodes; every `size` episodes it reports the window's success rate."""

    def __init__(self, size: int):
        self.size, self.count, self.successes, self.last_rate = size, 0, 0, 0.0

    def add(self, success: np.ndarray) -> float | None:
        self.count += len(success)
        self.successes += int(success.sum())
        if self.count < self.size:
            return None
        self.last_rate = self.successes / self.count
        self.count = self.successes = 0
        return self.last_rate

    def state_dict(self) -> dict:
        return {"count": self.count, "successes": self.successes, "last_rate": self.last_rate}

    def load_state_dict(self, state: dict) -> None:
        self.count, self.successes, self.last_rate = state["count"], state["successes"], state["last_rate"]


class AssistForceCurriculum:
    """Upward assistive force (fraction of body weight) applied while the torso is near vertical; scaled down
    by `decay` each window whose success rate beats the threshold, and removed once below `removed_below`."""

    def __init__(self, cfg: CurriculumCfg):
        self.cfg = cfg
        self.fraction = cfg.assist_force_init if cfg.assist_force else 0.0

    def advance(self) -> None:
        self.fraction *= self.cfg.assist_decay
        if self.fraction < self.cfg.assist_removed_below:
            self.fraction = 0.0

    def force(self, uprightness: np.ndarray, weight: np.ndarray, fraction: float | None = None) -> np.ndarray:
        """(N,) upward force in N; `fraction` overrides the curriculum's own level (the env's schedule cap)."""
        fraction = self.fraction if fraction is None else fraction
        if fraction == 0.0:
            return np.zeros_like(uprightness)
        return np.where(uprightness > self.cfg.assist_uprightness, fraction * weight, 0.0)


class TrainingSchedule:
    """Curricula that end at the real task, driven by the PPO iteration (the trainer calls `set_iteration`):
    the assist force is capped by a line falling to zero at `assist_zero_iteration`, whatever the success-gated
    decay did; randomization ranges, slopes and pushes ramp from `ramp_start_scale` of their full width to all of
    it at `ramp_full_iteration` (Section IV-F's full ranges from then on). The paper's gated decay alone never
    withdrew the assist here (success never reached its 60 % gate), so training never ended on the real task."""

    def __init__(self, cfg: CurriculumCfg):
        # None until a trainer drives it: an env used for evaluation, the viewer or tests gets the full
        # configured ranges and an uncapped assist.
        self.cfg, self.iteration = cfg, None

    def set_iteration(self, iteration: int) -> None:
        self.iteration = int(iteration)

    def _progress(self, end: int | None) -> float:
        return 1.0 if end is None or self.iteration is None else min(1.0, self.iteration / max(end, 1))

    @property
    def assist_cap(self) -> float:
        """Largest assist fraction allowed now."""
        if self.iteration is None or self.cfg.assist_zero_iteration is None:
            return float("inf")
        return self.cfg.assist_force_init * (1.0 - self._progress(self.cfg.assist_zero_iteration))

    @property
    def randomization_scale(self) -> float:
        if self.iteration is None:
            return 1.0
        start = self.cfg.ramp_start_scale
        return start + (1.0 - start) * self._progress(self.cfg.ramp_full_iteration)


class VelocityCurriculum:
    """Joint and base velocity limits move from loose to safe: limit = safe + level * (loose - safe), level
    going 1 -> 0 by `step` per successful window."""

    def __init__(self, cfg: CurriculumCfg):
        self.cfg = cfg
        self.level = 1.0 if cfg.velocity_curriculum else 0.0

    def advance(self) -> None:
        self.level = max(0.0, self.level - self.cfg.velocity_tighten_step)

    def limit(self, safe: float, loose: float) -> float:
        return safe + self.level * (loose - safe)


class ReverseCurriculum:
    """How far back along recorded get-ups the `getup` starts reach: `depth` = 0.1 draws states from the last
    tenth before the first stand, 1 from anywhere including the fallen pose itself. It deepens by `depth_step`
    whenever a window of these starts succeeds often enough (Florensa et al., 2017, "Reverse Curriculum
    Generation": start near the goal, move the starts away as the policy masters them)."""

    def __init__(self, cfg: GetupStartCfg):
        self.cfg = cfg
        self.depth = cfg.depth_init
        self.window = SuccessWindow(cfg.window_episodes)

    def update(self, success: np.ndarray) -> None:
        rate = self.window.add(success)
        if rate is not None and rate > self.cfg.success_threshold:
            self.depth = min(1.0, self.depth + self.cfg.depth_step)

    def state_dict(self) -> dict:
        return {"depth": self.depth, **self.window.state_dict()}  # flat, as the committed campaign checkpoint

    def load_state_dict(self, state: dict) -> None:
        self.depth = state["depth"]
        self.window.load_state_dict(state)


class StuckReplay:
    """The last `capacity` stuck starts (fallen, flat ground, timed out without standing): start pose, posture
    index and randomized parameters, replayed as whole episodes. Like prioritized level replay (Jiang et al.,
    2021) with the simplest score, "the policy failed here"; records leave the buffer as newer failures overwrite
    them (oldest first)."""

    def __init__(self, cfg: StuckReplayCfg):
        self.cfg = cfg
        self.records: dict[str, np.ndarray] = {}  # name -> (capacity, ...) array, allocated on the first add
        self.size = 0    # valid records
        self.next = 0    # ring slot the next record goes to
        self.added = 0   # records ever added (a log of how often starts got stuck)

    def add(self, **rows: np.ndarray) -> None:
        """Record n stuck starts: every keyword is an (n, ...) array (the same keywords on every call)."""
        n = len(next(iter(rows.values())))
        if n == 0:
            return
        if not self.records:
            self.records = {k: np.zeros((self.cfg.capacity, *np.shape(v)[1:]), np.asarray(v).dtype)
                            for k, v in rows.items()}
        slots = (self.next + np.arange(n)) % self.cfg.capacity
        for k, v in rows.items():
            self.records[k][slots] = v
        self.next = int((self.next + n) % self.cfg.capacity)
        self.size = min(self.size + n, self.cfg.capacity)
        self.added += n

    def choose(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """Which of n fallen-posture resets replay a record (boolean mask); none until `min_records` exist."""
        if self.cfg.fraction <= 0 or self.size < self.cfg.min_records:
            return np.zeros(n, dtype=bool)
        return rng.random(n) < self.cfg.fraction

    def sample(self, rng: np.random.Generator, n: int) -> dict[str, np.ndarray]:
        idx = rng.integers(self.size, size=n)
        return {k: v[idx].copy() for k, v in self.records.items()}

    def state_dict(self) -> dict:
        return {"records": {k: v.copy() for k, v in self.records.items()}, "size": self.size, "next": self.next,
                "added": self.added}

    def load_state_dict(self, state: dict) -> None:
        """Restore; a buffer saved with another capacity keeps its newest records that fit."""
        self.records, self.size, self.next, self.added = {}, 0, 0, state["added"]
        size, nxt = state["size"], state["next"]
        if size == 0:
            return
        saved = {k: np.asarray(v) for k, v in state["records"].items()}
        capacity = len(next(iter(saved.values())))
        order = (nxt - size + np.arange(size)) % capacity  # oldest first
        keep = order[-self.cfg.capacity:]
        added = self.added
        self.add(**{k: v[keep] for k, v in saved.items()})
        self.added = added
