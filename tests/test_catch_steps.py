"""tools/catch_steps.py: foot travel per window around the first stand and steps counted on a hand-made trial."""

import numpy as np
import pytest

from tools.catch_steps import analyse, count_steps


def test_windows_and_steps_of_a_hand_made_trial():
    dt, t_stand = 0.02, 50
    feet = np.zeros((1, 300, 2, 2))
    feet[0, 30:51, 0, 0] = np.linspace(0.0, 0.2, 21)  # left foot: 20 cm in the 0.4 s before standing
    feet[0, 51:, 0, 0] = 0.2
    feet[0, 60:63, 1, 1] = (0.01, 0.02, 0.03)         # right foot: one 3 cm step 0.2 s after (1 cm / 20 ms)
    feet[0, 63:, 1, 1] = 0.03
    feet[0, 200:, 1, 1] = 0.05                        # and one 2 cm step 3 s after
    out = analyse(feet, np.array([t_stand]), np.ones((1, 300), bool), dt)
    travel = {k: float(v[0]) for k, v in out["travel_cm"].items()}
    assert travel["rise: 1 s before"] == pytest.approx(20.0)
    assert travel["0-0.5 s after"] == pytest.approx(3.0)
    assert travel["0.5-2 s after"] == pytest.approx(0.0)
    assert travel["2 s after to the end"] == pytest.approx(2.0)
    assert out["steps"].tolist() == [2]               # the rise's sliding is before the stand: not counted


def test_count_steps_counts_runs_and_never_stood_trials_are_left_out():
    assert count_steps(np.array([[0, 1, 1, 0, 1, 0, 1, 1]], bool)).tolist() == [3]
    feet = np.zeros((2, 10, 2, 2))
    out = analyse(feet, np.array([3, -1]), np.ones((2, 10), bool), 0.02)
    assert out["steps"].tolist() == [0] and len(out["travel_cm"]["0-0.5 s after"]) == 1


def test_rise_reports_the_split_at_the_first_stand_and_the_travel_after_the_rise():
    from tools.catch_steps import rise

    dt, steps, t_stand = 0.02, 200, 50
    height = np.minimum(0.2 + 0.002 * np.arange(steps), 0.34)[None]     # 0.30 at the stand, 0.32 at step 60
    feet = np.zeros((1, steps, 2, 2))
    feet[0, :, 0, 1] = np.maximum(0.21 - 0.01 * np.clip(np.arange(steps) - t_stand, 0, None), 0.06)
    feet[0, :, 1, 1] = -feet[0, :, 0, 1]           # a 42 cm split closing 2 cm per step, to 12 cm at step 65
    base = np.zeros((1, steps, 2))
    base[0, 100:, 0] = 0.05                         # the base moves 5 cm later, after the rise
    out = rise(height, base, feet, np.array([t_stand]), np.ones((1, steps), bool), dt, top=0.32)
    assert out["width_0.0"][0] == pytest.approx(0.42) and out["width_2.0"][0] == pytest.approx(0.12)
    assert out["width_0.1"][0] == pytest.approx(0.32)
    assert out["height"][0] == pytest.approx(0.30) and out["t_top"][0] == pytest.approx(0.2)
    assert out["feet_rise"][0] == pytest.approx(20.0) and out["feet_after"][0] == pytest.approx(10.0)
    assert out["base_rise"][0] == pytest.approx(0.0) and out["base_after"][0] == pytest.approx(5.0)


def test_highest_reads_a_stuck_trials_top_and_its_split_there():
    from tools.catch_steps import highest

    height = np.array([[0.1, 0.25, 0.2, 0.9], [0.1, 0.3, 0.2, 0.2]])
    valid = np.array([[True, True, True, False], [True] * 4])          # trial 0's last step is not its own
    feet = np.zeros((2, 4, 2, 2))
    feet[:, 1, 0, 0] = 0.3                                              # 30 cm apart at step 1
    out = highest(height, feet, np.array([-1, 2]), valid)              # trial 1 stood: left out
    assert out["height"].tolist() == [0.25] and out["width"].tolist() == [0.3]
