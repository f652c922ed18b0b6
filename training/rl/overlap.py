"""Overlapped collection (issue 9): the next rollout is collected while the update of the last one runs.

On 2 cores neither phase keeps both busy (cpu preset, 512 envs: the rollout uses ~1.5 cores, the update ~1.5), so
running them side by side fills the gaps. The price is one update of lag: the rollout that the update of
iteration k+1 learns from was collected by the networks of iteration k. `MoEPPO.prepare_rollout` turns that into
decoupled PPO (clip and KL rule centred on the current policy, rows weighted by pi_current / pi_behaviour).

`RolloutWorker` is the algorithm's own `act` / `process_env_step` (rsl-rl's, unchanged) pointed at a copy of
the actor and critic and at a second storage, with an action-noise stream of its own: the update draws its
mini-batch permutation and L2C2 weights from torch's global stream at the same time, and a shared stream would
make the run depend on thread timing. Every rollout of an overlapped run goes through the worker (also the ones
collected alone, after a checkpoint), so the run is reproducible and a resume continues its streams.
"""

from __future__ import annotations

import copy
import threading
import time
from collections.abc import Callable

import torch
from rsl_rl.storage import RolloutStorage
from tensordict import TensorDict

from fallrec.training.rl.policy import UprightScaledGaussian
from fallrec.training.rl.ppo import MoEPPO


def collect_rollout(alg: MoEPPO, obs: TensorDict, step: Callable[[torch.Tensor], tuple], steps: int) -> TensorDict:
    """Fill `alg`'s storage with `steps` transitions from `obs` using its networks; `step(actions)` advances the env
    and returns (obs, rewards, dones, extras). Returns the last observation; returns are not computed here."""
    with torch.inference_mode():
        for _ in range(steps):
            obs, rewards, dones, extras = step(alg.act(obs))
            alg.process_env_step(obs, rewards, dones, extras)
    return obs


class RolloutWorker:
    def __init__(self, alg: MoEPPO, seed: int) -> None:
        # A shallow copy shares the algorithm's methods and hyper-parameters; networks, storage and the
        # transition being filled are its own, so the update can change the originals meanwhile.
        self.view = copy.copy(alg)
        self.view.actor = copy.deepcopy(alg.actor)
        self.view.critic = copy.deepcopy(alg.critic)
        self.view.storage = copy.deepcopy(alg.storage)
        self.view.storage.clear()
        self.view.transition = RolloutStorage.Transition()
        self.generator = torch.Generator(device=alg.device).manual_seed(seed)
        if not isinstance(self.view.actor.distribution, UprightScaledGaussian):
            raise TypeError("overlapped collection needs the UprightScaledGaussian action distribution")
        self.view.actor.distribution.generator = self.generator
        self.last_collect_s = 0.0  # wall time of the last started rollout
        self._thread: threading.Thread | None = None
        self._result: TensorDict | None = None
        self._error: BaseException | None = None

    def sync(self, alg: MoEPPO) -> None:
        """Collect with `alg`'s current networks (parameters, normalizers, action std)."""
        with torch.no_grad():
            self.view.actor.load_state_dict(alg.actor.state_dict())
            self.view.critic.load_state_dict(alg.critic.state_dict())

    def collect(self, obs: TensorDict, step: Callable[[torch.Tensor], tuple], steps: int) -> TensorDict:
        """`collect_rollout` into the worker's storage with its networks (the returns are computed later by
        `MoEPPO.prepare_rollout`, with the learner's critic)."""
        return collect_rollout(self.view, obs, step, steps)

    def start(self, obs: TensorDict, step: Callable[[torch.Tensor], tuple], steps: int) -> None:
        """`collect` in a thread (torch ops, MuJoCo's rollout and numpy release the GIL)."""
        if self._thread is not None:
            raise RuntimeError("a rollout is already being collected")

        def run() -> None:
            start = time.perf_counter()
            try:
                self._result = self.collect(obs, step, steps)
            except BaseException as err:  # re-raised in the trainer's thread by join()
                self._error = err
            self.last_collect_s = time.perf_counter() - start

        self._result, self._error = None, None
        self._thread = threading.Thread(target=run, name="fallrec-rollout", daemon=True)
        self._thread.start()

    def join(self) -> TensorDict:
        """Wait for the started rollout; its last observation (or the worker thread's exception)."""
        if self._thread is None:
            raise RuntimeError("no rollout was started")
        self._thread.join()
        self._thread = None
        if self._error is not None:
            raise self._error
        return self._result  # type: ignore[return-value]

    @property
    def storage(self) -> RolloutStorage:
        return self.view.storage

    @storage.setter
    def storage(self, value: RolloutStorage) -> None:
        self.view.storage = value
