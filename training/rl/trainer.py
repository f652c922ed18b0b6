"""The trainer: one run of MoE-PPO on the fall-recovery env, with resumable, atomic checkpoints and TensorBoard
logs, and `run_recipe`, which runs a recipe's phases as one run (recipe.py). The command line is train.py.

Run directory: config.json (resolved preset, env config, seed, world size; a recipe run adds the recipe and its
phase), tb/ (TensorBoard), checkpoints/ (model_<it>.pt every K iterations and latest.pt, all written tmp +
os.replace), and on finish policy.pt (the small inference checkpoint) and policy.onnx (export.py).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import statistics
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from rich.console import Console

from fallrec.training.rl.check import Check, CheckCfg, CheckResult
from fallrec.training.rl.export import default_env_factory, export_checkpoint, policy_metadata, write_policy
from fallrec.training.rl.overlap import RolloutWorker, collect_rollout
from fallrec.training.rl.policy import DeterministicPolicy
from fallrec.training.rl.policy_io import (
    FORMAT_VERSION,
    TRAIN_FORMAT,
    CheckpointError,
    atomic_save,
    load_state_checked,
    read_checkpoint,
)
from fallrec.training.rl.ppo import MoEPPO
from fallrec.training.rl.presets import Preset, as_json, config_diff, preset_identity, with_added_fields
from fallrec.training.rl.recipe import PhaseProgress, Recipe, describe_end
from fallrec.training.sim.config import env_cfg_from_overrides
from fallrec.training.sim.mirror import policy_mirrors


@dataclass
class Distributed:
    rank: int = 0
    local_rank: int = 0
    world_size: int = 1

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @classmethod
    def from_env(cls) -> Distributed:
        return cls(int(os.getenv("RANK", "0")), int(os.getenv("LOCAL_RANK", "0")), int(os.getenv("WORLD_SIZE", "1")))

    def init(self, device: str) -> None:
        """NCCL for GPU learners, gloo on CPU (rsl-rl-lib's runner hard-codes NCCL)."""
        if self.enabled and not dist.is_initialized():
            backend = "nccl" if device.startswith("cuda") else "gloo"
            dist.init_process_group(backend=backend, rank=self.rank, world_size=self.world_size)

    def multi_gpu_cfg(self) -> dict | None:
        if not self.enabled:
            return None
        return {"global_rank": self.rank, "local_rank": self.local_rank, "world_size": self.world_size}


@dataclass
class IterationTimes:
    """Seconds of one training iteration. Overlapped: `collect_s` is the next rollout's, collected beside the
    update, and `wall_s` is less than their sum."""

    collect_s: float
    learn_s: float
    wall_s: float
    overlapped: bool = False  # the next iteration's rollout was collected beside this update
    rollout_ready: bool = False  # this iteration's rollout was collected beside the last update (collect_s 0)


class EpisodeStats:
    """Episode returns/lengths (last 100, as rsl-rl's logger) and per-iteration means of the env's log dict."""

    def __init__(self, num_envs: int, device: str) -> None:
        self.returns: deque[float] = deque(maxlen=100)
        self.lengths: deque[float] = deque(maxlen=100)
        self.success: deque[float] = deque(maxlen=200)
        self.unassisted: deque[float] = deque(maxlen=256)  # the env's probe slice: the real task
        self.cur_return = torch.zeros(num_envs, device=device)
        self.cur_length = torch.zeros(num_envs, device=device)
        self.log_sums: dict[str, list[float]] = {}

    def add_step(self, rewards: torch.Tensor, dones: torch.Tensor, extras: dict) -> None:
        self.cur_return += rewards
        self.cur_length += 1
        done_ids = dones.nonzero(as_tuple=False).squeeze(-1)
        if len(done_ids):
            self.returns.extend(self.cur_return[done_ids].tolist())
            self.lengths.extend(self.cur_length[done_ids].tolist())
            self.cur_return[done_ids] = 0
            self.cur_length[done_ids] = 0
        for key, value in extras.get("log", {}).items():
            values = value.float().reshape(-1).tolist() if isinstance(value, torch.Tensor) else [float(value)]
            self.log_sums.setdefault(key, []).extend(values)
            if key == "Episode/success":
                self.success.extend(values)
            elif key == "Episode/unassisted_success":
                self.unassisted.extend(values)

    def state_dict(self) -> dict[str, list[float]]:
        """The finished-episode windows (what Train/* and a recipe's end condition read), for a checkpoint."""
        return {name: list(getattr(self, name)) for name in ("returns", "lengths", "success", "unassisted")}

    def load_state_dict(self, state: dict[str, list[float]]) -> None:
        for name, values in state.items():
            getattr(self, name).extend(values)

    def pop_log_means(self) -> dict[str, float]:
        means = {k: statistics.fmean(v) for k, v in self.log_sums.items() if v}
        self.log_sums = {}
        return means

    @property
    def mean_return(self) -> float | None:
        return statistics.fmean(self.returns) if self.returns else None

    @property
    def success_rate(self) -> float | None:
        return statistics.fmean(self.success) if self.success else None

    @property
    def unassisted_success_rate(self) -> float | None:
        return statistics.fmean(self.unassisted) if self.unassisted else None


class Trainer:
    def __init__(
        self,
        preset: Preset,
        out_dir: str | os.PathLike,
        num_envs: int,
        seed: int,
        device: str = "cpu",
        resume: bool = False,
        env_factory: Callable = default_env_factory,
        distributed: Distributed | None = None,
        console: Console | None = None,
        export_on_finish: bool = True,
        init_from: str | os.PathLike | None = None,
        recipe: Recipe | None = None,
        phase_index: int = 0,
        check: CheckCfg | None = None,
    ) -> None:
        self.export_on_finish = export_on_finish
        # A recipe run (recipe.py): the recipe, and which phase of it this Trainer runs (set once restored).
        self.recipe, self.phase_index = recipe, phase_index
        self.phase: PhaseProgress | None = None
        self.preset, self.num_envs, self.seed, self.device = preset, num_envs, seed, device
        self.dist = distributed or Distributed()
        self.out = Path(out_dir)
        self.ckpt_dir = self.out / "checkpoints"
        self.console = console or Console(stderr=False)
        # A run started from another run's checkpoint (--init-from): provenance, kept in config.json.
        self.init_from = None if init_from is None else {"checkpoint": str(init_from)}
        # Where the actor of a run started from a warm start (rl/bc.py) came from; kept in every checkpoint.
        self.warm_start: dict | None = None
        # Earlier versions of the recipe this run trained under (fallrec-train --resume --recipe-update).
        self.recipe_revisions: list[dict] = []
        identity = preset_identity(preset)
        self.run_config = {
            "preset": identity,
            "num_envs": num_envs,
            "seed": seed,
            "world_size": self.dist.world_size,
            "device": device,
        }
        # A recipe's later phase starts in the run directory that holds the phase before it.
        self._prepare_run_dir(resume, next_phase=recipe is not None and phase_index > 0 and init_from is not None)

        torch.manual_seed(seed + self.dist.rank)
        self.env_cfg = env_cfg_from_overrides(preset.env_overrides)
        if self.dist.enabled:  # K processes share the machine's cores
            self.env_cfg.nthread = max(1, (os.cpu_count() or 1) // self.dist.world_size)
        self.env = env_factory(self.env_cfg, num_envs, seed + self.dist.rank)
        groups = tuple(getattr(self.env, "reward_group_names", ()))
        if preset.algo.reward_groups and groups != preset.algo.reward_groups:
            raise ValueError(f"preset {preset.name} learns reward groups {preset.algo.reward_groups}, the env "
                             f"returns {groups or 'none'}")
        obs = self.env.get_observations().to(device)
        mirror = None
        if preset.algo.lambda_mirror > 0.0:
            if not hasattr(self.env, "robot"):
                raise ValueError(f"preset {preset.name}: the mirror loss needs an env with a robot description")
            mirror = policy_mirrors(self.env.robot, preset.policy.history_len)
        self.alg = MoEPPO.build(
            obs, num_envs, self.env.num_actions, preset.policy, preset.algo, preset.critic_hidden, device,
            self.dist.multi_gpu_cfg(), mirror,
        )
        self.iteration = 0  # completed iterations
        self.total_samples = 0
        # Training compute: the wall time of the iterations and checks since iteration `compute_since` (0 unless
        # the run resumed a checkpoint from before this count existed), carried across resumes, phases and
        # --init-from like the sample count. Recording and fitting a warm start are not in it.
        self.compute_s, self.compute_since = 0.0, 0
        self.stats = EpisodeStats(num_envs, device)
        self._collector_rng: torch.Tensor | None = None  # the worker's action-noise stream, from a checkpoint
        if resume:
            self._load_latest()
        elif self.init_from is not None:
            self._start_from(Path(self.init_from["checkpoint"]))
        if self.recipe_revisions and "iteration" not in self.recipe_revisions[-1]:
            self.recipe_revisions[-1]["iteration"] = self.iteration  # where the revision took over
        if recipe is not None and self.phase is None:  # a phase that starts now (not restored from a checkpoint)
            self.phase = PhaseProgress(recipe.name, phase_index, recipe.phases[phase_index].name, self.iteration)
        # Overlapped collection (AlgoCfg.overlap_collection, overlap.py); one process only: with torchrun the
        # ranks already share the cores.
        self.worker: RolloutWorker | None = None
        self._rollout_waiting = False  # the worker's storage holds a rollout collected beside the last update
        self._env_means: dict[str, float] = {}  # the env's log means of the last iteration's rollout
        if preset.algo.overlap_collection and not self.dist.enabled:
            self.worker = RolloutWorker(self.alg, seed + 7_000_003 + 7919 * self.iteration)
            if self._collector_rng is not None:
                self.worker.generator.set_state(self._collector_rng)
        if self.dist.enabled:
            self.alg.broadcast_parameters()
        # The check of the mean policy (check.py): a recipe's, or the caller's; on the main process only.
        check = check if check is not None else (recipe.check if recipe is not None else None)
        self.check = Check(check, policy_metadata(self.env, preset), self.env_cfg.nthread) if check else None
        self.writer = None
        if self.dist.is_main:
            from torch.utils.tensorboard import SummaryWriter

            # purge_step drops events the killed run logged after its checkpoint (steps > iteration)
            self.writer = SummaryWriter(str(self.out / "tb"), purge_step=self.iteration + 1 if resume else None)

    # ------------------------------------------------------------------------------------------ run dir

    def _prepare_run_dir(self, resume: bool, next_phase: bool = False) -> None:
        config_path = self.out / "config.json"
        if resume:
            if not config_path.is_file():
                raise CheckpointError(f"{self.out}: nothing to resume (no config.json)")
            saved = json.loads(config_path.read_text())
            begun = (saved.get("phase") or {}).get("index")
            # A recipe run stopped before the first checkpoint of a phase it began: config.json names that phase,
            # and a revision (--recipe-update) has reopened the one before it. What trained is then the latest
            # checkpoint's settings, which _load_latest compares.
            reopened = (self.recipe is not None and begun is not None and begun > self.phase_index
                        and (self.ckpt_dir / "latest.pt").is_file())
            mismatch = [] if reopened else config_diff(with_added_fields(saved.get("run", {})), self.run_config)
            if mismatch:
                raise CheckpointError(f"{config_path}: the run was started with different settings: {mismatch}")
            self.init_from = saved.get("init_from")
            self._keep_revisions(saved)
            return
        if (self.ckpt_dir / "latest.pt").exists() and not next_phase:
            raise FileExistsError(f"{self.out} already holds a run; pass --resume or choose another --out")
        if next_phase and config_path.is_file():
            self._keep_revisions(json.loads(config_path.read_text()))
        if self.dist.is_main:
            self.ckpt_dir.mkdir(parents=True, exist_ok=True)

    def _keep_revisions(self, saved: dict) -> None:
        """The run's earlier recipe versions stay on record; a recipe that differs from the one config.json holds
        (--recipe-update) adds that one, with the iteration it was replaced at."""
        self.recipe_revisions = list(saved.get("recipe_revisions", []))
        if self.recipe is not None and "recipe" in saved and as_json(saved["recipe"]) != as_json(
                self.recipe.to_dict()):
            self.recipe_revisions.append({"recipe": saved["recipe"], "revised_at": time.strftime("%Y-%m-%dT%H:%M:%S")})

    def _write_config(self) -> None:
        env_cfg = dataclasses.asdict(self.env_cfg)
        data = {"run": self.run_config, "save_interval": self.preset.save_interval, "preset_name": self.preset.name,
                "env": env_cfg, "torch": torch.__version__}
        if self.init_from is not None:
            data["init_from"] = self.init_from
        if self.warm_start is not None:
            data["warm_start"] = self.warm_start
        if self.check is not None and self.recipe is None:  # a recipe's check is in its recipe
            data["check"] = dataclasses.asdict(self.check.cfg)
        if self.recipe is not None:
            data["recipe"] = self.recipe.to_dict()
            if self.recipe_revisions:
                data["recipe_revisions"] = self.recipe_revisions
            data["phase"] = {"index": self.phase.index, "name": self.phase.name,
                             "start_iteration": self.phase.start_iteration}
        tmp = self.out / ".config.json.tmp"
        tmp.write_text(json.dumps(data, indent=2, default=str))
        os.replace(tmp, self.out / "config.json")

    # ------------------------------------------------------------------------------------- checkpoints

    def _checkpoint(self) -> dict:
        return {
            "format": TRAIN_FORMAT,
            "version": FORMAT_VERSION,
            "iteration": self.iteration,
            "total_samples": self.total_samples,
            "run": self.run_config,
            "alg": self.alg.save(),
            "learning_rate": self.alg.learning_rate,
            "torch_rng": torch.get_rng_state(),
            "env_state": self.env.state_dict() if hasattr(self.env, "state_dict") else {},
            "episode_stats": self.stats.state_dict(),
            "compute": {"seconds": self.compute_s, "since_iteration": self.compute_since},
            **({"recipe_phase": self.phase.state_dict()} if self.phase is not None else {}),
            **({"collector_rng": self.worker.generator.get_state()} if self.worker is not None else {}),
            **({"warm_start": self.warm_start} if self.warm_start is not None else {}),
        }

    def save_checkpoint(self) -> None:
        if not self.dist.is_main:
            return
        data = self._checkpoint()
        atomic_save(data, self.ckpt_dir / f"model_{self.iteration}.pt")
        atomic_save(data, self.ckpt_dir / "latest.pt")

    def _load_latest(self) -> None:
        path = self.ckpt_dir / "latest.pt"
        if not path.exists() and self.ckpt_dir.is_dir() and not any(self.ckpt_dir.glob("model_*.pt")):
            if self.init_from is not None:  # a run started --init-from, killed before its first checkpoint
                self._start_from(Path(self.init_from["checkpoint"]))
                return
            self.console.print(f"{path}: no checkpoint yet (killed before iteration K), starting from 0")
            return
        data = read_checkpoint(path, TRAIN_FORMAT, map_location=self.device)
        mismatch = config_diff(with_added_fields(data.get("run", {})), self.run_config)
        if mismatch:
            raise CheckpointError(f"{path}: checkpoint is from a different run configuration: {mismatch}")
        self._restore(data, path)
        self.stats.load_state_dict(data.get("episode_stats", {}))
        if self.recipe is not None:
            state = data.get("recipe_phase")
            if state is None or state["index"] != self.phase_index or state["recipe"] != self.recipe.name:
                raise CheckpointError(f"{path}: not a checkpoint of phase {self.phase_index} of recipe "
                                      f"{self.recipe.name!r} (it holds {state})")
            self.phase = PhaseProgress.from_state(state)
            # a revision (a higher cap, another rule, a raised budget) may reopen the phase
            self.phase.resume_under(self.recipe, self.iteration, self.total_samples, self.dist.world_size)

    def _start_from(self, path: Path) -> None:
        """Continue another run's checkpoint under this run's settings: the same networks (architecture must
        match), optimizer, normalizers, learning rate, counters, random streams and env curricula."""
        data = read_checkpoint(path, TRAIN_FORMAT, map_location=self.device)
        self._restore(data, path)
        if self.warm_start is not None and self.iteration == 0:
            # A warm start holds networks only (rl/bc.py): the run draws its random streams from its own seed.
            torch.manual_seed(self.seed + self.dist.rank)
        if self.preset.algo.schedule != "adaptive":  # a fixed rate is this run's setting, not the parent's last
            self.alg.learning_rate = self.preset.algo.learning_rate
            for group in self.alg.optimizer.param_groups:
                group["lr"] = self.alg.learning_rate
        self.init_from.update(iteration=self.iteration, total_samples=self.total_samples,
                              sha256=hashlib.sha256(path.read_bytes()).hexdigest(),
                              preset=data.get("run", {}).get("preset", {}).get("name"))

    def _restore(self, data: dict, path: Path) -> None:
        alg_state = data["alg"]
        load_state_checked(self.alg.actor, alg_state["actor_state_dict"], f"{path} (actor)")
        load_state_checked(self.alg.critic, alg_state["critic_state_dict"], f"{path} (critic)")
        self.alg.load(alg_state, strict=True)
        self.alg.learning_rate = data["learning_rate"]
        self.iteration, self.total_samples = data["iteration"], data["total_samples"]
        compute = data.get("compute") or {"seconds": 0.0, "since_iteration": self.iteration}  # older: from here on
        self.compute_s, self.compute_since = float(compute["seconds"]), int(compute["since_iteration"])
        torch.set_rng_state(data["torch_rng"])  # the same action-noise stream the run would have drawn
        self._collector_rng = data.get("collector_rng")  # an overlapped run's worker stream
        self.warm_start = data.get("warm_start")
        if data.get("env_state"):
            self.env.load_state_dict(data["env_state"])

    # ------------------------------------------------------------------------------------------ training

    def _env_step(self, actions: torch.Tensor) -> tuple:
        obs, rewards, dones, extras = self.env.step(actions.to(self.env.device))
        obs, rewards, dones = obs.to(self.device), rewards.to(self.device), dones.to(self.device)
        self.stats.add_step(rewards, dones, extras)
        return obs, rewards, dones, extras

    def _set_schedule(self, iteration: int) -> None:
        if hasattr(self.env, "schedule"):
            self.env.schedule.set_iteration(iteration)

    def _rollout(self, obs):
        """One rollout into the algorithm's storage, with its current networks, and its returns."""
        obs = collect_rollout(self.alg, obs, self._env_step, self.preset.algo.num_steps_per_env)
        with torch.inference_mode():
            self.alg.compute_returns(obs)
        return obs

    def _collect(self, obs):
        """This iteration's rollout, collected now (not during the last update)."""
        self._set_schedule(self.iteration)
        if self.worker is None:
            return self._rollout(obs)
        self.worker.sync(self.alg)
        obs = self.worker.collect(obs, self._env_step, self.preset.algo.num_steps_per_env)
        self.worker.storage = self.alg.swap_storage(self.worker.storage)
        self.alg.prepare_rollout(obs, late=False)
        return obs

    def train_iteration(self, obs, rollout_ready: bool, prefetch: bool) -> tuple[Any, dict, IterationTimes]:
        """One PPO iteration: collect its rollout unless `rollout_ready` (collected beside the last update), then
        update. With `prefetch` (overlapped runs) the worker collects the next iteration's rollout meanwhile,
        with the networks from before this update; the main thread first prepares this iteration's late rollout
        (MoEPPO.prepare_rollout, a forward pass) beside the worker, then updates. Returns the last observation,
        the losses and the times."""
        start = time.perf_counter()
        collect_s = 0.0
        if not rollout_ready:
            obs = self._collect(obs)
            collect_s = time.perf_counter() - start
        late = self._rollout_waiting
        if late:  # the worker's storage becomes the learner's; the worker refills the other one
            self.worker.storage = self.alg.swap_storage(self.worker.storage)
            self._rollout_waiting = False
        learn_start = time.perf_counter()
        if prefetch:
            if self.worker is None:
                raise RuntimeError("prefetch needs overlapped collection (AlgoCfg.overlap_collection)")
            # The env's per-step log of this iteration's rollout, before the worker adds the next one's.
            self._env_means = self.stats.pop_log_means()
            self.worker.sync(self.alg)
            self._set_schedule(self.iteration + 1)
            self.worker.start(obs, self._env_step, self.preset.algo.num_steps_per_env)
        if late:
            self.alg.prepare_rollout(obs, late=True)
        self.alg.actor_frozen = self.iteration < self.preset.algo.actor_warmup_iterations
        losses = self.alg.update()
        learn_s = time.perf_counter() - learn_start
        if prefetch:
            obs = self.worker.join()
            collect_s = self.worker.last_collect_s
            self._rollout_waiting = True
        else:
            self._env_means = self.stats.pop_log_means()
        return obs, losses, IterationTimes(collect_s, learn_s, time.perf_counter() - start, prefetch, rollout_ready)

    def _fits(self, samples: int) -> bool:
        """Whether `samples` more stay within the recipe's sample budget (Recipe.max_samples; none: always)."""
        budget = self.recipe.max_samples if self.recipe is not None else None
        return budget is None or self.total_samples + samples <= budget

    def _budget_spent(self, samples_per_it: int) -> bool:
        """End the recipe here if another iteration would pass its sample budget (PhaseProgress.budget_spent)."""
        if self.phase is None or self._fits(samples_per_it):
            return False
        self.phase.done = self.phase.budget_spent = True
        return True

    def _checkpoint_due(self, iteration: int, total_iterations: int) -> bool:
        return iteration % self.preset.save_interval == 0 or iteration == total_iterations

    def learn(self, total_iterations: int, progress: bool = True) -> None:
        if self.dist.is_main:
            self._write_config()
        self.alg.train_mode()
        buf = getattr(self.env, "episode_length_buf", None)
        if self.preset.random_initial_episode_time and buf is not None and not buf.any():
            # Every robot at t = 0: a new Trainer's env (no checkpoint holds physics states, so after a resume or
            # --init-from too). Spread the episode clocks, or each iteration's batch sees one phase of the
            # episode (the anneal run's reward swung 9-30 with the 12.5-iteration episode period for its first
            # ~50 iterations). A generator of its own keeps a resumed torch stream as saved.
            gen = torch.Generator().manual_seed(self.seed + self.dist.rank + 7919 * self.iteration)
            buf[:] = torch.randint(0, int(self.env.max_episode_length), buf.shape, generator=gen)
        obs = self.env.get_observations().to(self.device)
        samples_per_it = self.num_envs * self.preset.algo.num_steps_per_env * self.dist.world_size
        bar = _progress(self.console, progress and self.dist.is_main)
        task = bar.add_task("train", total=total_iterations, completed=self.iteration) if bar else None
        ready = False  # the storage holds this iteration's rollout (collected during the last update)
        if self.phase is not None and self.writer is not None:
            self.writer.add_text("Recipe/phase", f"phase {self.phase.index + 1}/{len(self.recipe.phases)} "
                                 f"`{self.phase.name}` from iteration {self.phase.start_iteration}: "
                                 f"{self.preset.name}, {self.num_envs} envs", self.iteration)
        phase_done = self.phase is not None and self.phase.done
        if not phase_done and self._budget_spent(samples_per_it):  # a phase that starts at the recipe's budget
            self.save_checkpoint()
            phase_done = True
        try:
            while self.iteration < total_iterations and not phase_done:
                # Collect the next rollout during this update unless a checkpoint follows it: a checkpoint holds
                # no rollout in flight, so the rollout after it is collected by its networks, as after a resume.
                following = self.iteration + 1
                prefetch = (self.worker is not None and following < total_iterations
                            and not self._checkpoint_due(following, total_iterations)
                            and self._fits(2 * samples_per_it))
                obs, losses, times = self.train_iteration(obs, ready, prefetch)
                ready = prefetch
                self.iteration += 1
                self.total_samples += samples_per_it
                checked = self._run_check()
                self.compute_s += times.wall_s + (checked.seconds if checked is not None else 0.0)
                if self.phase is not None:
                    phase_done = self.phase.advance(self.recipe.phases[self.phase.index], self.iteration,
                                                    self.stats.unassisted_success_rate,
                                                    checked.success if checked is not None else None)
                    phase_done = self._budget_spent(samples_per_it) or phase_done
                line = self._log(losses, times, samples_per_it)
                if checked is not None:
                    line += "\n" + self._log_check(checked)
                if bar is not None:
                    bar.update(task, completed=self.iteration)
                if self.dist.is_main:
                    (bar.console if bar else self.console).print(line, markup=False, highlight=False, soft_wrap=True)
                if self._checkpoint_due(self.iteration, total_iterations) or phase_done:
                    self.save_checkpoint()
        finally:
            if bar is not None:
                bar.stop()
        if self.dist.enabled:
            self._check_ranks_in_sync()
        if self.dist.is_main:
            if self.export_on_finish:
                self.export()
            self.writer.flush()

    def _run_check(self) -> CheckResult | None:
        """The check due after this iteration (every CheckCfg.every iterations), on every rank the same policy;
        the main process runs it and the others take its success, so a recipe's phases end together."""
        if self.check is None or self.iteration % self.check.cfg.every != 0:
            return None
        result = None
        if self.dist.is_main:
            with torch.random.fork_rng(devices=[]):  # building the copy draws initial weights: not from the run's
                policy = DeterministicPolicy.from_actor(self.alg.actor)  # stream, which stays as without checks
            result = self.check.run(policy, self.iteration)
        if self.dist.enabled:
            shared = [result]
            dist.broadcast_object_list(shared, src=0)
            result = shared[0]
        return result

    def _log_check(self, result: CheckResult) -> str:
        if self.writer is not None:
            for key in ("success", "never_stood", "fell_after_standing", "unstable"):
                self.writer.add_scalar(f"Check/{key}", getattr(result, key), self.iteration)
            for posture, value in result.by_posture.items():
                self.writer.add_scalar(f"Check/success_{posture}", value, self.iteration)
            self.writer.add_scalar("Perf/check_time", result.seconds, self.iteration)
        line = result.line(self.check.cfg.trials) + f" | {self.compute_s / 3600:.2f} h of training compute"
        if self.compute_since:
            line += f" since iteration {self.compute_since}"
        cond = self.recipe.phases[self.phase.index].end_when if self.phase is not None else None
        if cond is not None and cond.check_plateau is not None:  # how close the phase is to its end
            gain = self.phase.window_gain(cond)
            k = cond.check_plateau
            floor = f" once they average {100 * cond.plateau_min:g} %" if cond.plateau_min else ""
            line += (f" | phase {self.phase.name}: " + (f"last {k} checks {100 * gain:+.1f} points over the {k} "
                     f"before (ends below {100 * cond.min_gain:+g}{floor})" if gain is not None else
                     f"plateau rule from {2 * k} checks"))
        return line

    def close(self) -> None:
        if self.check is not None:
            self.check.close()
        if self.writer is not None:
            self.writer.close()
        if hasattr(self.env, "close"):
            self.env.close()

    def _log(self, losses: dict[str, float], times: IterationTimes, samples: int) -> str:
        it, stats, alg = self.iteration, self.stats, self.alg
        collect_time, learn_time = times.collect_s, times.learn_s
        fps = samples / times.wall_s
        env_means = self._env_means
        gate = alg.gate_usage.tolist() if alg.gate_usage is not None else []
        std = alg.actor.output_std.mean().item()
        height_cm = 100 * losses["height_mse"] ** 0.5 if "height_mse" in losses else None
        if self.writer is not None:
            w = self.writer
            for key, value in losses.items():
                w.add_scalar(f"Loss/{key}", value, it)
            w.add_scalar("Loss/learning_rate", alg.learning_rate, it)
            w.add_scalar("Policy/mean_std", std, it)
            for i, g in enumerate(gate):
                w.add_scalar(f"Gate/expert_{i}", g, it)
            if height_cm is not None:
                w.add_scalar("Estimator/rmse_cm", height_cm, it)
            for key, value in env_means.items():
                w.add_scalar(key, value, it)
            w.add_scalar("Perf/samples_per_s", fps, it)
            w.add_scalar("Perf/collection_time", collect_time, it)
            w.add_scalar("Perf/learning_time", learn_time, it)
            w.add_scalar("Perf/iteration_time", times.wall_s, it)
            w.add_scalar("Perf/compute_hours", self.compute_s / 3600.0, it)
            if self.phase is not None:
                w.add_scalar("Recipe/phase", self.phase.index, it)
            if stats.mean_return is not None:
                w.add_scalar("Train/mean_reward", stats.mean_return, it)
                w.add_scalar("Train/mean_episode_length", statistics.fmean(stats.lengths), it)
            if stats.success_rate is not None:
                w.add_scalar("Train/success_rate", stats.success_rate, it)
            if stats.unassisted_success_rate is not None:
                w.add_scalar("Train/unassisted_success", stats.unassisted_success_rate, it)
        reward = f"{stats.mean_return:7.2f}" if stats.mean_return is not None else "    n/a"
        success = _percent(stats.success_rate)
        unassisted = _percent(stats.unassisted_success_rate)
        height = f"{height_cm:5.2f} cm" if height_cm is not None else "  n/a"
        gates = " ".join(f"{g:.2f}" for g in gate) or "n/a"
        depth = env_means.get("Curriculum/getup_depth")  # only with getup starts (the `reverse` route)
        depth = f" | getup depth {depth:.2f}" if depth is not None else ""
        if times.overlapped:  # the next rollout was collected beside this update
            phases = f"collect {collect_time:.2f}s beside learn {learn_time:.2f}s"
        elif times.rollout_ready:
            phases = f"learn {learn_time:.2f}s, rollout collected beside the last one"
        else:
            phases = f"collect {collect_time:.2f}s + learn {learn_time:.2f}s"
        phase = "" if self.phase is None else (f"phase {self.phase.index + 1}/{len(self.recipe.phases)} "
                                               f"{self.phase.name} | ")
        return (f"it {it:5d} | {phase}{fps / 1000:5.1f}k samples/s ({phases}) | "
                f"reward {reward} | success {success} unassisted {unassisted} | std {std:.2f} | "
                f"height err {height} | gate [{gates}] | lr {alg.learning_rate:.1e}{depth}")

    def _check_ranks_in_sync(self) -> None:
        """All ranks must end with the same parameters (averaged gradients, same updates); record the checksums."""
        digest = parameter_digest(self.alg)
        gathered: list = [None] * self.dist.world_size
        dist.all_gather_object(gathered, digest)
        if self.dist.is_main:
            (self.out / "distributed.json").write_text(json.dumps({"rank_digests": gathered}, indent=2))
        if len(set(gathered)) != 1:
            raise RuntimeError(f"ranks ended with different parameters: {gathered}")

    def export(self) -> None:
        """Inference checkpoint and ONNX (with deployment metadata) of the final policy."""
        write_policy(self.out, self.alg.actor, self.env, self.preset, self.iteration)


def _percent(rate: float | None) -> str:
    return f"{100 * rate:5.1f}%" if rate is not None else "  n/a"


def parameter_digest(alg: MoEPPO) -> str:
    h = hashlib.sha256()
    for module in (alg.actor, alg.critic):
        for name, tensor in module.state_dict().items():
            h.update(name.encode())
            h.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def default_num_threads(world_size: int = 1) -> int:
    """fallrec-train's torch threads per process: all cores shared by the processes. Env and update alternate,
    so both use every core (measured, 2 cores, cpu preset: 7.0k samples/s with 2 threads, 5.2k with 1)."""
    return max(1, (os.cpu_count() or 1) // world_size)


def _progress(console: Console, enabled: bool):
    if not enabled or not console.is_terminal:
        return None
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeElapsedColumn, TimeRemainingColumn

    bar = Progress("[bold]training", BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), "eta",
                   TimeRemainingColumn(), console=console)
    bar.start()
    return bar


def check_warm_start(path: str | os.PathLike) -> dict:
    """A checkpoint a recipe may start from: a warm start (rl/bc.py: iteration 0 and a `warm_start` field), not a
    trained run's checkpoint (its counters, curricula and schedule would put phase 1 in the middle of a run)."""
    data = read_checkpoint(path, TRAIN_FORMAT)
    if data.get("warm_start") is None or data.get("iteration") != 0:
        raise CheckpointError(f"{path}: a recipe starts from a warm start (python -m fallrec.training.rl.bc fit), "
                              f"not from a trained run's checkpoint (iteration {data.get('iteration')}); continue "
                              "a trained run with --init-from CHECKPOINT --stage NAME")
    return data


def check_recipe_start(warm_start: str | os.PathLike | None, resume: bool) -> None:
    """A recipe run starts fresh, from a warm start (check_warm_start), or resumes: never both."""
    if warm_start is not None:
        if resume:
            raise ValueError("--init-from starts a new run from a warm start; to continue it later pass only "
                             "--resume")
        check_warm_start(warm_start)


def recipe_warm_start(recipe: Recipe, out: Path, seed: int, env_factory: Callable = default_env_factory,
                      distributed: Distributed | None = None, console: Console | None = None) -> Path:
    """The recipe's warm start (Recipe.warm_start) of a new run: <out>/warm_start/getups.npz recorded by the
    planner in phase 1's training env, then bc.pt cloned from it; each is reused if a killed run left it."""
    from fallrec.training.rl import bc  # the planner and the recording env load only for recipes that clone

    ws, console = recipe.warm_start, console or Console()
    folder = out / "warm_start"
    data_path, ckpt = folder / "getups.npz", folder / "bc.pt"
    if ckpt.is_file():
        check_warm_start(ckpt)
        return ckpt
    if distributed is not None and distributed.enabled:
        raise ValueError(f"recipe {recipe.name!r} clones the planner before phase 1, in one process: run "
                         f"`fallrec-train --recipe {recipe.name} --out {out}` without torchrun until it trains, "
                         "then --resume under torchrun")
    preset = recipe.phase_preset(0)
    folder.mkdir(parents=True, exist_ok=True)
    if not data_path.is_file():
        console.print(f"recipe {recipe.name}: warm start, {ws.robots} planner get-ups of at most {ws.seconds:g} s "
                      f"-> {data_path}")
        bc.record_dataset(preset, ws.robots, ws.seconds, seed, ws.hold_s, log=console.print).save(data_path)
    console.print(f"recipe {recipe.name}: warm start, cloning {data_path} into phase 1's actor -> {ckpt}")
    bc.fit_to_checkpoint(data_path, preset, ckpt, bc.FitCfg(epochs=ws.epochs, seed=seed), env_factory,
                         log=console.print)  # both files are written whole or not at all (tmp + rename)
    return ckpt


def run_recipe(recipe: Recipe, out: str | os.PathLike, seed: int = 0, device: str = "cpu", resume: bool = False,
               env_factory: Callable = default_env_factory, distributed: Distributed | None = None,
               console: Console | None = None, progress: bool = True, torch_compile: bool = False,
               save_interval: int | None = None, warm_start: str | os.PathLike | None = None) -> None:
    """Run a recipe's phases in one run directory. With `resume`, continue where checkpoints/latest.pt is: inside
    its phase, or at the start of the next one when it is the checkpoint that ended its phase. A recipe with a
    sample budget (Recipe.max_samples) ends, exported, once another iteration would pass it. `warm_start`: a new
    run's first phase starts from this warm-start checkpoint (check_warm_start) instead of fresh networks."""
    out, console = Path(out), console or Console()
    latest = out / "checkpoints" / "latest.pt"
    index, init_from, inside = 0, None, resume
    check_recipe_start(warm_start, resume)
    init_from = warm_start
    if warm_start is None and recipe.warm_start is not None and not (resume and latest.exists()):
        init_from = recipe_warm_start(recipe, out, seed, env_factory, distributed, console)
    if resume and latest.exists():
        data = read_checkpoint(latest, TRAIN_FORMAT)
        state = data.get("recipe_phase")
        if state is None:
            raise CheckpointError(f"{latest}: not a checkpoint of a recipe run")
        done = PhaseProgress.from_state(state)
        done.resume_under(recipe, data["iteration"], data["total_samples"],  # a revision may reopen it
                         distributed.world_size if distributed is not None else 1)
        if done.budget_spent:
            if not (out / "policy.pt").is_file():  # killed between the last checkpoint and the export
                export_checkpoint(latest, out)
            console.print(f"{out}: recipe {recipe.name!r} has spent its budget of {recipe.max_samples} samples")
            return
        index, inside = (done.index + 1, False) if done.done else (done.index, True)
        init_from = latest if done.done else None
    if index >= len(recipe.phases):
        console.print(f"{out}: every phase of recipe {recipe.name!r} is done")
        return
    last = len(recipe.phases) - 1
    for i in range(index, last + 1):
        preset = recipe.phase_preset(i)
        preset.algo.torch_compile = torch_compile  # speed only, not part of the run's identity
        if save_interval is not None:  # how often, not what is learned: not part of the identity either
            preset.save_interval = save_interval
        trainer = Trainer(preset, out, recipe.phase_envs(i), seed, device, inside,
                          env_factory=env_factory, distributed=distributed, console=console,
                          export_on_finish=i == last, init_from=init_from, recipe=recipe, phase_index=i)
        phase = recipe.phases[i]
        end = trainer.phase.start_iteration + phase.iterations
        if trainer.dist.is_main:
            until = "" if phase.end_when is None else ", or " + describe_end(phase.end_when)
            console.print(f"[bold]fallrec-train[/bold] recipe {recipe.name}, phase {i + 1}/{last + 1} "
                          f"{phase.name}: {trainer.preset.name}, {trainer.num_envs} envs, iteration "
                          f"{trainer.iteration} -> at most {end}{until}, out {out}")
        try:
            trainer.learn(end, progress=progress)
            spent = trainer.phase.budget_spent
            if spent and i != last and trainer.dist.is_main:
                trainer.export()
        finally:
            trainer.close()
        if spent:
            if trainer.dist.is_main:
                console.print(f"recipe {recipe.name}: budget of {recipe.max_samples} samples spent at "
                              f"{trainer.total_samples} samples (iteration {trainer.iteration}), phase {i + 1}")
            return
        init_from, inside = latest, False


