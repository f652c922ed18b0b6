"""Action and observation latency at physics-substep resolution (Section IV-F), modelled separately.

A policy step spans `decimation` physics substeps. A robot with action latency d substeps keeps applying
older joint targets for the first d substeps after a new action; with observation latency e substeps its
observation is the sensor reading e substeps old. Both are vectorized over robots.
"""

from __future__ import annotations

import numpy as np


class ActionDelay:
    """Per-substep joint targets for robots with per-robot action latency of 0..2*decimation substeps."""

    def __init__(self, num_envs: int, num_joints: int, decimation: int):
        self.decimation = decimation
        self.max_lag = 2  # policy steps; latencies up to 2 * decimation substeps
        self.targets = np.zeros((self.max_lag + 1, num_envs, num_joints))  # [0] newest
        self.delay = np.zeros(num_envs, dtype=np.int64)  # substeps

    def reset(self, ids: np.ndarray, targets: np.ndarray, delay_substeps: np.ndarray) -> None:
        self.targets[:, ids] = targets
        self.delay[ids] = delay_substeps

    def push(self, targets: np.ndarray) -> np.ndarray:
        """Queue this step's targets; returns the (N, decimation, J) targets each substep applies."""
        self.targets = np.roll(self.targets, 1, axis=0)
        self.targets[0] = targets
        k = np.arange(self.decimation)
        # Substep k applies the newest target that has arrived: lag = ceil((d - k) / decimation), >= 0.
        lag = np.clip(-((k[None, :] - self.delay[:, None]) // self.decimation), 0, self.max_lag)
        env = np.arange(self.targets.shape[1])[:, None]
        return self.targets[lag, env]


class ObservationDelay:
    """Ring of the last `depth` substeps of sensordata; reads each robot's reading `delay` substeps old."""

    def __init__(self, num_envs: int, nsensor: int, depth: int):
        self.buffer = np.zeros((num_envs, depth, nsensor))  # [:, -1] newest
        self.delay = np.zeros(num_envs, dtype=np.int64)

    def reset(self, ids: np.ndarray, sensors: np.ndarray, delay_substeps: np.ndarray) -> None:
        self.buffer[ids] = sensors[:, None, :]
        self.delay[ids] = delay_substeps

    def push(self, substep_sensors: np.ndarray) -> np.ndarray:
        """Append (N, decimation, S) new readings; returns the (N, S) delayed reading of every robot."""
        n = substep_sensors.shape[1]
        self.buffer[:, :-n] = self.buffer[:, n:]
        self.buffer[:, -n:] = substep_sensors
        return self.buffer[np.arange(len(self.delay)), -1 - self.delay]
