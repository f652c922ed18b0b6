import numpy as np

from fallrec.training.sim.latency import ActionDelay, ObservationDelay


def test_action_delay_applies_targets_after_the_right_number_of_substeps():
    dec = 4
    delays = np.arange(0, 9)  # 0 .. 8 substeps (0 .. 40 ms at 200 Hz)
    ad = ActionDelay(len(delays), 1, dec)
    ad.reset(np.arange(len(delays)), np.zeros((len(delays), 1)), delays)
    applied = []  # absolute substep -> target value of each robot
    for step in range(1, 5):  # policy step t issues target value t at substep 4 * (t - 1)
        out = ad.push(np.full((len(delays), 1), float(step)))
        applied.extend(out[:, k, 0] for k in range(dec))
    applied = np.array(applied)  # (substeps, robots)
    for r, d in enumerate(delays):
        for s in range(applied.shape[0]):
            # Newest target issued at or before substep s - d; before anything arrived, the reset target 0.
            expected = max(0, (s - d) // dec + 1) if s - d >= 0 else 0
            assert applied[s, r] == expected, (d, s)


def test_observation_delay_returns_reading_delay_substeps_old():
    od = ObservationDelay(3, 1, depth=9)
    od.reset(np.arange(3), np.zeros((3, 1)), np.array([0, 3, 8]))
    for step in range(4):
        readings = np.arange(4 * step + 1, 4 * step + 5, dtype=float)  # substep index, 1-based
        out = od.push(np.tile(readings[None, :, None], (3, 1, 1)))
    newest = 16.0
    np.testing.assert_array_equal(out[:, 0], [newest, newest - 3, newest - 8])
