"""sim/trials.py: the trial loop's early end and the held-stand bookkeeping the get-up recordings share."""

from types import SimpleNamespace

import numpy as np
import torch

from fallrec.training.sim.trials import HeldStand, StepTimes, run_trials


class RisingEnv:
    """n robots whose base rises 5 cm per step from 0.1 m; robot 2 is ended by the env (unstable) at step 1."""

    step_dt = 0.02

    def __init__(self, n: int):
        self.n, self.t = n, 0

    def get_observations(self):
        return torch.zeros(self.n, 1)

    @property
    def snapshot(self):
        h = np.full(self.n, 0.1 + 0.05 * self.t)
        return SimpleNamespace(base_height=h, uprightness=np.ones(self.n))

    def step(self, actions):
        self.t += 1
        dones = torch.zeros(self.n, dtype=torch.bool)
        dones[2] = self.t == 2
        return self.get_observations(), None, dones, {}


def test_held_stand_counts_unbroken_standing_and_ends_when_every_robot_is_done_or_out():
    held = HeldStand(3, hold=2)
    alive = np.ones(3, bool)
    assert not held.update(0, np.array([True, True, False]), alive)
    assert not held.update(1, np.array([True, False, False]), alive)   # robot 1's run breaks
    assert held.done.tolist() == [2, -1, -1] and held.active.tolist() == [1, 2]
    assert not held.update(2, np.array([True, True, True]), alive)
    assert held.update(3, np.array([False, True, False]), np.array([True, True, False]))  # 1 done, 2 out
    assert held.done.tolist() == [2, 4, -1] and held.window_end(10).tolist() == [2, 4, 10]


def test_run_trials_ends_when_on_step_says_so_and_later_steps_stay_invalid():
    env, times = RisingEnv(3), StepTimes()
    held = HeldStand(3, hold=2)
    seen = []

    def on_step(t, s, alive):
        seen.append(t)
        return held.update(t, s.base_height >= 0.3, alive)

    record = run_trials(env, lambda obs: torch.zeros(3, 1), 3, 20, on_step, times)
    # Heights 0.15, 0.20, ... : standing (>= 0.3) from step 3 on, held 2 steps by step 4; robot 2 out at step 1.
    assert seen == [0, 1, 2, 3, 4] and times.steps == 5
    assert held.done.tolist() == [5, 5, -1]
    assert record.valid[:2, :5].all() and not record.valid[:, 5:].any()
    assert record.valid[2].tolist()[:2] == [True, False]
    np.testing.assert_allclose(record.base_height[0, :5], [0.15, 0.2, 0.25, 0.3, 0.35], rtol=1e-6)
