"""PPO from rsl-rl-lib 5.5.1 plus the height-estimator MSE (eq. 3), MoE auxiliary loss (eq. 7-9) and L2C2 (eq. 13).

rsl-rl-lib has no auxiliary-loss hook, so `update()` is re-stated here: the surrogate, clipped value loss, entropy
bonus and adaptive-KL learning-rate rule are rsl_rl's `PPO.update` (pinned version), the extra terms are added to
the same backward pass. Rollout (`act`, `process_env_step`, `compute_returns`) is inherited unchanged.

Multi-critic PPO (HoST; AlgoCfg.reward_groups, critics.py): one critic per reward group, returns and GAE per group,
the surrogate's advantage the weighted sum of the groups' normalized advantages; no groups is rsl-rl's PPO.

Mirror loss (AlgoCfg.lambda_mirror, not in the paper): Huber(mu(M_o s) - M_a mu(s)) on a share of each mini-batch,
with M_o, M_a the robot's left-right mirror maps of the history and the actions (sim/mirror.py), so the policy
learns the right-side get-up from the left-side one and back (Mittal et al., "Symmetry considerations for learning
task symmetric robot policies", ICRA 2024; rsl-rl's symmetry module offers the same loss).

A rollout collected one update late (overlapped collection, overlap.py) is learned from as decoupled PPO
(Hilton, Cobbe & Schulman, "Batch size-invariance for policy optimization", 2022): `prepare_rollout` re-centres
the clip range and the adaptive-KL rule on the current policy and weights each row by pi_current / pi_behaviour.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import torch
import torch.nn as nn
from rsl_rl.algorithms import PPO
from rsl_rl.models import MLPModel
from rsl_rl.storage import RolloutStorage
from tensordict import TensorDict

from fallrec.training.rl import aux_losses
from fallrec.training.rl.critics import GroupStorage, group_advantages, group_critic
from fallrec.training.rl.policy import HeadOutput, MoEActorModel, PolicyCfg
from fallrec.training.rl.presets import AlgoCfg
from fallrec.training.sim.mirror import Mirror

OBS_GROUPS = {"actor": ["policy"], "critic": ["critic"]}
HEIGHT_KEY = "height"  # obs group with the privileged base height (N, 1): the estimator's label
# Upper bound of the importance weight pi_current / pi_behaviour of a late rollout's row. One update moves the
# policy by a KL of ~0.02 (measured, cpu preset), so weights spread ~ +-20 %; the bound only stops a rare outlier
# from dominating a mini-batch (IMPALA's V-trace truncates its weights the same way, at 1).
BEHAVIOUR_WEIGHT_CAP = 2.0


@dataclass
class ModelInputs:
    """What the models read for one mini-batch. The observation normalizers change only after an update, so the
    rollout is normalized once per update (`get_latent`, as each forward would); the L2C2 partner s_t+1 of a row
    is the row N further on (same env, next step)."""

    rows: torch.Tensor  # (B,) storage rows t * N + n of the mini-batch
    actor: torch.Tensor  # (B, D_a) normalized actor input of s_t
    critic: torch.Tensor  # (B, D_c) normalized critic input
    upright: torch.Tensor | None  # (B,) UprightScaledGaussian's input (-g_z of the newest frame), else None
    height: torch.Tensor | None  # (B,) the estimator's label (eq. 3), None without a "height" obs group
    next_rows: torch.Tensor  # (B,) row of s_t+1 (clamped into the rollout where there is none)
    next_valid: torch.Tensor  # (B,) bool: transition t not terminal (not done) and s_t+1 stored in this rollout
    next_actor: torch.Tensor | None  # (M, D_a) s_t+1 of the first M rows (M: AlgoCfg.l2c2_fraction of B)
    next_critic: torch.Tensor | None  # (M, D_c)
    weight: torch.Tensor | None = None  # (B,) pi_current / pi_behaviour of a late rollout's rows, else None
    mirrored_actor: torch.Tensor | None = None  # (K, D_a) normalized actor input of M_o s_t, first K rows


def _l2c2_sum(out: torch.Tensor, out_interp: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Sum over the valid rows of ||f(s) - f(s_hat)||^2 (aux_losses.masked_l2c2 before its division)."""
    sq = (out.float() - out_interp.float()).square().reshape(out.shape[0], -1).sum(-1)
    return (sq * valid.float()).sum()


def mirror_disagreement(mirrored: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean over rows of the Huber distance (delta 1, summed over joints) between mu(M_o s) and M_a mu(s). Huber,
    not squared: runs/bc-warmup's policy disagrees with its mirror image by a median of 0.15 and a mean of 32
    (squared, summed over joints) over its own states, a few states far off; squared, those rows set the update
    (the first try, weight 1: unassisted success 82 -> 0 % within 20 iterations)."""
    return nn.functional.smooth_l1_loss(mirrored, target, reduction="none", beta=1.0).sum(-1).mean()


def update_normalization(model: MLPModel, obs: TensorDict) -> None:
    """`model.update_normalization(obs)` (rsl_rl's EmpiricalNormalization.update, single process) with the batch
    variance as the two-pass mean of squared deviations instead of torch.var: the same statistics up to rounding.
    On the cpu preset's 12288 x 540 rollout torch.var's dim-0 reduction took ~50 ms (~4 % of an update), this ~7.
    Multi-GPU, and a normalizer that no longer learns (eval, `until` reached), take the library's own path."""
    norm = model.obs_normalizer
    if (not model.obs_normalization or torch.distributed.is_initialized() or not norm.training
            or (norm.until is not None and norm.count >= norm.until)):
        model.update_normalization(obs)
        return
    groups = model.obs_groups
    x = obs[groups[0]] if len(groups) == 1 else torch.cat([obs[group] for group in groups], dim=-1)
    mean_x = x.mean(dim=0, keepdim=True)
    var_x = (x - mean_x).square_().mean(dim=0, keepdim=True)
    norm.count += x.shape[0]
    rate = x.shape[0] / norm.count
    delta_mean = mean_x - norm._mean
    norm._mean += rate * delta_mean
    norm._var += rate * (var_x - norm._var + delta_mean * (mean_x - norm._mean))
    norm._std = torch.sqrt(norm._var)


class MoEPPO(PPO):
    actor: MoEActorModel
    critic: MLPModel

    def __init__(
        self,
        actor: MoEActorModel,
        critic: MLPModel,
        storage: RolloutStorage,
        cfg: AlgoCfg,
        device: str = "cpu",
        multi_gpu_cfg: dict | None = None,
        mirror: tuple[Mirror, Mirror] | None = None,
    ) -> None:
        super().__init__(
            actor,
            critic,
            storage,
            num_learning_epochs=cfg.num_learning_epochs,
            num_mini_batches=cfg.num_mini_batches,
            clip_param=cfg.clip_param,
            gamma=cfg.gamma,
            lam=cfg.lam,
            value_loss_coef=cfg.value_loss_coef,
            entropy_coef=cfg.entropy_coef,
            learning_rate=cfg.learning_rate,
            max_grad_norm=cfg.max_grad_norm,
            use_clipped_value_loss=cfg.use_clipped_value_loss,
            schedule=cfg.schedule,
            desired_kl=cfg.desired_kl,
            use_mixed_precision=cfg.bf16_autocast,
            device=device,
            multi_gpu_cfg=multi_gpu_cfg,
        )
        if not 0.0 < cfg.l2c2_fraction <= 1.0:
            raise ValueError(f"AlgoCfg.l2c2_fraction must lie in (0, 1], got {cfg.l2c2_fraction}")
        self.cfg = cfg
        if not 0.0 < cfg.mirror_fraction <= 1.0:
            raise ValueError(f"AlgoCfg.mirror_fraction must lie in (0, 1], got {cfg.mirror_fraction}")
        if cfg.lambda_mirror < 0.0:
            raise ValueError(f"AlgoCfg.lambda_mirror must be >= 0, got {cfg.lambda_mirror}")
        # (index, sign) tensors of the history map and of the action map; None without them (then an update with
        # lambda_mirror > 0 is an error; building only to act or to load weights is not).
        self._obs_mirror = self._action_mirror = None
        if mirror is not None:
            self._obs_mirror, self._action_mirror = (
                (torch.as_tensor(m.index, device=device), torch.as_tensor(m.sign, dtype=torch.float32, device=device))
                for m in mirror)
        # Multi-critic (critics.py): the groups' advantage weights, None for one critic on the summed reward.
        self.group_weights = (torch.tensor(cfg.reward_group_weights, device=device) if cfg.reward_groups else None)
        # Fused Adam: one kernel per step instead of ~10 per parameter (the unfused step cost ~10% of an update).
        # The estimator has its own Adam at a fixed lr (eq. 3), so the adaptive-KL schedule does not move it.
        self.optimizer = torch.optim.Adam(
            [*self.actor.policy_parameters(), *self.critic.parameters()], lr=cfg.learning_rate, fused=True
        )
        est_params = self.actor.estimator_parameters()
        self.estimator_optimizer = torch.optim.Adam(est_params, lr=cfg.estimator_lr, fused=True) if est_params else None
        self.gate_usage: torch.Tensor | None = None  # (E,) mean gate weights over the last update
        self._behaviour_weight: torch.Tensor | None = None  # (T, N, 1), set by prepare_rollout for a late rollout
        self._late_terms: dict[str, torch.Tensor] = {}  # its statistics, logged with the next update's losses
        # The networks as the update calls them (`_networks`): eager, or torch.compile'd (AlgoCfg.torch_compile).
        # act() and checkpoints always use the modules themselves.
        self._networks_fn: Callable[..., tuple[HeadOutput, torch.Tensor]] = self._networks
        self._compile_unproven = cfg.torch_compile  # True until a compiled mini-batch step has gone through
        # Critic warm-up (AlgoCfg.actor_warmup_iterations; the trainer sets it per iteration): the update leaves
        # the actor's policy parameters as they are and the learning rate where it is.
        self.actor_frozen = False
        if cfg.torch_compile:
            self._networks_fn = torch.compile(self._networks)

    @classmethod
    def build(
        cls,
        obs: TensorDict,
        num_envs: int,
        num_actions: int,
        policy_cfg: PolicyCfg,
        algo_cfg: AlgoCfg,
        critic_hidden: tuple[int, ...],
        device: str = "cpu",
        multi_gpu_cfg: dict | None = None,
        mirror: tuple[Mirror, Mirror] | None = None,
    ) -> MoEPPO:
        distribution = {"class_name": "fallrec.training.rl.policy:UprightScaledGaussian",
                        "init_std": policy_cfg.init_std, "std_range": policy_cfg.std_range,
                        "upright_scale": policy_cfg.upright_std_scale, "uprightness": policy_cfg.std_scale_uprightness}
        actor = MoEActorModel(obs, OBS_GROUPS, "actor", num_actions, policy_cfg, True, distribution)
        actor.obs_normalizer.until = algo_cfg.actor_normalizer_until  # update_normalization honours it
        critic = MLPModel(obs, OBS_GROUPS, "critic", 1, critic_hidden, "elu", obs_normalization=True)
        storage_args = ("rl", num_envs, algo_cfg.num_steps_per_env, obs, [num_actions], device)
        if algo_cfg.reward_groups:
            groups = len(algo_cfg.reward_groups)
            critic, storage = group_critic(critic, groups, critic_hidden), GroupStorage(groups, *storage_args)
        else:
            storage = RolloutStorage(*storage_args)
        return cls(actor.to(device), critic.to(device), storage, algo_cfg, device, multi_gpu_cfg, mirror)

    def _autocast(self) -> torch.autocast:
        return torch.autocast(torch.device(self.device).type, dtype=torch.bfloat16, enabled=self.use_mixed_precision)

    def act(self, obs: TensorDict) -> torch.Tensor:
        # Same precision as update(): the stored log-probs then match the update's first forward pass, so
        # bf16 rounding does not show up as spurious policy change in the PPO ratio.
        with self._autocast():
            return super().act(obs)

    def process_env_step(self, obs: TensorDict, rewards: torch.Tensor, dones: torch.Tensor, extras: dict) -> None:
        """rsl-rl's, learning a multi-critic run from the env's per-group rewards, extras["reward_groups"] (N, G)."""
        if self.group_weights is not None:
            if "reward_groups" not in extras:
                raise KeyError("AlgoCfg.reward_groups is set but the env's step returns no extras['reward_groups']")
            rewards = extras["reward_groups"].to(self.device)
            rewards = rewards.squeeze(-1) if rewards.shape[-1] == 1 else rewards  # one group: rsl-rl's (N,)
        super().process_env_step(obs, rewards, dones, extras)

    def compute_returns(self, obs: TensorDict) -> None:
        """rsl-rl's returns and GAE (per group: every operation is per column); with groups, the advantage is
        critics.group_advantages, HoST's weighted sum of the groups' normalized advantages."""
        super().compute_returns(obs)
        if self.group_weights is not None:
            st = self.storage
            st.advantages = group_advantages(st.returns, st.values, self.group_weights)

    def swap_storage(self, storage: RolloutStorage) -> RolloutStorage:
        """Learn next from `storage`, filled by a rollout worker (overlap.py); returns the storage it replaces,
        cleared, for the worker to refill. `prepare_rollout` then computes its returns."""
        spare, self.storage = self.storage, storage
        spare.clear()
        return spare

    def prepare_rollout(self, last_obs: TensorDict, late: bool) -> None:
        """Returns and advantages of the stored rollout, with this critic (`last_obs`: the observation after it).

        `late`: the rollout was collected with the networks from before the last update (beside that update).
        Then one forward pass of the current networks over the rollout replaces the stored values, log-probs and
        distribution parameters, so the clipped surrogate, value clipping and adaptive-KL rule measure the policy
        change of this update alone, as for a fresh rollout; the surrogate of each row is weighted by
        pi_current / pi_behaviour (capped at BEHAVIOUR_WEIGHT_CAP) so that it stays an estimate for the current
        policy. (The time-out bootstrap already added to the rewards keeps the worker critic's value.)"""
        st = self.storage
        with torch.inference_mode():
            if late:
                obs, actions = st.observations.flatten(0, 1), st.actions.flatten(0, 1)
                with self._autocast():
                    values = self.critic(obs).float()
                    head = self.actor.mlp.forward_all(self.actor.get_latent(obs))
                self.actor.update_distribution(head.actions, self.actor.distribution_uprightness(obs))
                log_prob = self.actor.get_output_log_prob(actions).view_as(st.actions_log_prob)
                log_ratio = log_prob - st.actions_log_prob
                weight = log_ratio.exp()
                self._behaviour_weight = weight.clamp(max=BEHAVIOUR_WEIGHT_CAP)
                self._late_terms = {"behaviour_weight": weight.mean(),
                                    "behaviour_capped": (weight > BEHAVIOUR_WEIGHT_CAP).float().mean(),
                                    "behaviour_kl": ((weight - 1) - log_ratio).mean()}  # k3 estimator of KL
                st.values.copy_(values.view_as(st.values))
                st.actions_log_prob.copy_(log_prob)
                params = self.actor.output_distribution_params
                for stored, param in zip(st.distribution_params, params, strict=True):  # type: ignore[arg-type]
                    stored.copy_(param.reshape(stored.shape))
            self.compute_returns(last_obs)

    def _mini_batches(self) -> Iterator[tuple[RolloutStorage.Batch, ModelInputs]]:
        """rsl_rl's mini_batch_generator (one permutation, reused every epoch), plus L2C2 partners.

        The rollout is gathered in permutation order once per update, so every mini-batch of every epoch is a slice,
        and the model inputs are normalized then (as each forward's get_latent would: the normalizers change only
        after the update). L2C2 pairs the first M rows of each mini-batch with their s_t+1, gathered once too.
        """
        if self.cfg.lambda_mirror > 0.0 and self._obs_mirror is None:
            raise ValueError("AlgoCfg.lambda_mirror > 0 needs the robot's mirror maps (history, actions): "
                             "MoEPPO.build(..., mirror=sim.mirror.policy_mirrors(robot, history_len))")
        st = self.storage
        n_envs, total = st.num_envs, st.num_envs * st.num_transitions_per_env
        mb_size = total // self.num_mini_batches
        indices = torch.randperm(self.num_mini_batches * mb_size, device=self.device)
        num_l2c2 = self._l2c2_rows(mb_size) if self.cfg.use_l2c2 else 0
        # Row t * N + n is step t of env n: s_t+1 of row r is row r + N, a transition only if step t did not end
        # the episode and t + 1 < T.
        next_idx = (indices + n_envs).clamp(max=total - 1)
        next_valid = (st.dones.flatten(0, 1).squeeze(-1)[indices] == 0) & (indices < total - n_envs)
        all_obs = st.observations.flatten(0, 1)

        def take(t: torch.Tensor) -> torch.Tensor:
            return t.flatten(0, 1)[indices]

        actions, values, returns = take(st.actions), take(st.values), take(st.returns)
        old_log_prob, advantages = take(st.actions_log_prob), take(st.advantages)
        old_params = tuple(take(p) for p in st.distribution_params)  # type: ignore[union-attr]
        weights = take(self._behaviour_weight).squeeze(-1) if self._behaviour_weight is not None else None
        # Normalized once in storage order, then gathered: every row and its L2C2 partner read the same table
        # (normalizing is per row, so this equals normalizing the gathered rows).
        with torch.no_grad():
            actor_all, critic_all = self.actor.get_latent(all_obs), self.critic.get_latent(all_obs)
        actor_in, critic_in = actor_all[indices], critic_all[indices]

        def leading(k: int) -> torch.Tensor:
            """Positions of the first k rows of every mini-batch, in mini-batch order."""
            first = torch.arange(self.num_mini_batches, device=self.device)[:, None] * mb_size
            return (first + torch.arange(k, device=self.device)).reshape(-1)

        next_actor = next_critic = None
        if num_l2c2:
            next_rows = next_idx[leading(num_l2c2)]
            next_actor, next_critic = actor_all[next_rows], critic_all[next_rows]
        num_mirror = self._mirror_rows(mb_size) if self.cfg.lambda_mirror > 0.0 else 0
        mirrored = self.mirrored_input(actor_in[leading(num_mirror)]) if num_mirror else None
        upright = self.actor.distribution_uprightness(all_obs)  # as MoEActorModel.forward computes it
        upright = upright[indices] if upright is not None else None
        height = all_obs[HEIGHT_KEY].reshape(-1).float()[indices] if HEIGHT_KEY in all_obs.keys() else None
        for _ in range(self.num_learning_epochs):
            for i in range(self.num_mini_batches):
                rows, l2c2_rows = slice(i * mb_size, (i + 1) * mb_size), slice(i * num_l2c2, (i + 1) * num_l2c2)
                batch = RolloutStorage.Batch(
                    actions=actions[rows],
                    values=values[rows],
                    advantages=advantages[rows],
                    returns=returns[rows],
                    old_actions_log_prob=old_log_prob[rows],
                    old_distribution_params=tuple(p[rows] for p in old_params),
                )
                inputs = ModelInputs(
                    rows=indices[rows],
                    actor=actor_in[rows],
                    critic=critic_in[rows],
                    upright=upright[rows] if upright is not None else None,
                    height=height[rows] if height is not None else None,
                    next_rows=next_idx[rows],
                    next_valid=next_valid[rows],
                    next_actor=next_actor[l2c2_rows] if next_actor is not None else None,
                    next_critic=next_critic[l2c2_rows] if next_critic is not None else None,
                    weight=weights[rows] if weights is not None else None,
                    mirrored_actor=mirrored[i * num_mirror:(i + 1) * num_mirror] if mirrored is not None else None,
                )
                yield batch, inputs

    def _l2c2_rows(self, batch_size: int) -> int:
        """M, the rows of a mini-batch of B that L2C2 (eq. 13) is evaluated on: l2c2_fraction of B, at least 1."""
        return batch_size if self.cfg.l2c2_fraction >= 1.0 else max(1, round(self.cfg.l2c2_fraction * batch_size))

    def _mirror_rows(self, batch_size: int) -> int:
        """K, the rows of a mini-batch of B that the mirror loss is evaluated on: mirror_fraction of B, at least 1."""
        return max(1, round(self.cfg.mirror_fraction * batch_size))

    def mirrored_input(self, actor_in: torch.Tensor) -> torch.Tensor:
        """The normalized actor input of the mirrored observations, from the normalized input (B, D_a): normalizing
        is affine per feature and the mirror a signed permutation, so M_o applies in raw coordinates in between."""
        index, sign = self._obs_mirror
        norm = self.actor.obs_normalizer
        if not hasattr(norm, "_mean"):  # no observation normalization
            return actor_in[:, index] * sign
        mean, scale = norm._mean.reshape(-1), norm._std.reshape(-1) + norm.eps
        return ((actor_in[:, index] * scale[index] + mean[index]) * sign - mean) / scale

    def mirror_actions(self, actions: torch.Tensor) -> torch.Tensor:
        """M_a on (..., A) actions (joint targets: the legs swap, yaw and roll flip sign)."""
        index, sign = self._action_mirror
        return actions[..., index] * sign

    def _adapt_learning_rate(self, batch: RolloutStorage.Batch, distribution_params: tuple) -> float:
        """rsl_rl's adaptive-KL rule, unchanged; returns the mean KL."""
        with torch.inference_mode():
            kl_mean = torch.mean(self.actor.get_kl_divergence(batch.old_distribution_params, distribution_params))
            if self.is_multi_gpu:
                torch.distributed.all_reduce(kl_mean, op=torch.distributed.ReduceOp.SUM)
                kl_mean /= self.gpu_world_size
            if self.gpu_global_rank == 0:
                if kl_mean > self.desired_kl * 2.0:
                    self.learning_rate = max(1e-5, self.learning_rate / 1.5)
                elif self.desired_kl / 2.0 > kl_mean > 0.0:
                    self.learning_rate = min(1e-2, self.learning_rate * 1.5)
            if self.is_multi_gpu:
                lr_tensor = torch.tensor(self.learning_rate, device=self.device)
                torch.distributed.broadcast(lr_tensor, src=0)
                self.learning_rate = lr_tensor.item()
            for param_group in self.optimizer.param_groups:
                param_group["lr"] = self.learning_rate
        return kl_mean.item()

    def _ppo_loss(self, batch: RolloutStorage.Batch, values: torch.Tensor, log_prob: torch.Tensor,
                  weight: torch.Tensor | None = None) -> tuple:
        """rsl_rl's clipped surrogate and (clipped) value loss; `weight` (B,) scales each row's surrogate (a late
        rollout's pi_current / pi_behaviour, decoupled PPO)."""
        ratio = torch.exp(log_prob - torch.squeeze(batch.old_actions_log_prob))
        adv = torch.squeeze(batch.advantages)
        surrogate = torch.max(-adv * ratio, -adv * torch.clamp(ratio, 1.0 - self.clip_param, 1.0 + self.clip_param))
        if weight is not None:
            surrogate = surrogate * weight
        if self.use_clipped_value_loss:
            value_clipped = batch.values + (values - batch.values).clamp(-self.clip_param, self.clip_param)
            value_loss = torch.max((values - batch.returns).pow(2), (value_clipped - batch.returns).pow(2)).mean()
        else:
            value_loss = (batch.returns - values).pow(2).mean()
        return surrogate.mean(), value_loss

    def _networks(
        self,
        actor_in: torch.Tensor,
        critic_in: torch.Tensor,
        next_actor: torch.Tensor | None = None,
        next_critic: torch.Tensor | None = None,
        u: torch.Tensor | None = None,
        mirrored_actor: torch.Tensor | None = None,
    ) -> tuple[HeadOutput, torch.Tensor]:
        """The actor's head and the critic's MLP (forward minus normalizer) on the normalized inputs of a mini-batch
        of B rows; with `next_*` (M rows) on [s; s_hat], s_hat = interpolate_states(s[:M], s_next, u) (eq. 13).
        The normalizer is affine per feature, so s_hat is the normalized interpolated observation. One function,
        so that torch.compile fuses the interpolation into building the inputs. Only the first B height estimates
        enter a loss (eq. 3), so the estimator's backward runs on those alone. `mirrored_actor` (K rows, the mirror
        loss's) go last into the actor's call: its output rows are [s; s_hat; M_o s]."""
        b = actor_in.shape[0]
        if next_actor is not None:
            m = next_actor.shape[0]
            actor_in = torch.cat([actor_in, aux_losses.interpolate_states(actor_in[:m], next_actor, u)])
            critic_in = torch.cat([critic_in, aux_losses.interpolate_states(critic_in[:m], next_critic, u)])
        if mirrored_actor is not None:
            actor_in = torch.cat([actor_in, mirrored_actor])
        return self.actor.mlp.forward_all(actor_in, estimator_grad_rows=b), self.critic.mlp(critic_in).float()

    def _losses(
        self, batch: RolloutStorage.Batch, inputs: ModelInputs, u: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, dict, HeadOutput]:
        """Total loss of one mini-batch, its named terms (logged) and the head's output on the batch.

        L2C2 (eq. 13) interpolates the normalized inputs (the normalizer is affine per feature, so this is the
        normalized interpolated observation) and evaluates s_hat in the same actor and critic calls as s, on
        [s; s_hat]. `u` (M,) fixes the interpolation weights (tests); otherwise drawn from U(0, 1).
        """
        cfg, terms = self.cfg, {}
        b = inputs.actor.shape[0]
        l2c2 = cfg.use_l2c2 and inputs.next_actor is not None
        m = 0
        if l2c2:
            m = inputs.next_actor.shape[0]
            if u is None:
                u = torch.rand(m, device=self.device)
                if cfg.l2c2_u_low != 0.0:  # HoST's smoothness loss: u ~ U(-1, 1)
                    u = cfg.l2c2_u_low + (1.0 - cfg.l2c2_u_low) * u
            out, values_all = self._networks_fn(inputs.actor, inputs.critic, inputs.next_actor, inputs.next_critic, u,
                                                mirrored_actor=inputs.mirrored_actor)
        else:
            out, values_all = self._networks_fn(inputs.actor, inputs.critic, mirrored_actor=inputs.mirrored_actor)
        head = HeadOutput(*(t[:b] if t is not None else None for t in out))
        values = values_all[:b]
        self.actor.last_output = head
        self.actor.update_distribution(head.actions, inputs.upright)  # no sample drawn: only log-probs are needed
        log_prob = self.actor.get_output_log_prob(batch.actions)
        if self.desired_kl is not None and self.schedule == "adaptive" and not self.actor_frozen:
            terms["kl"] = torch.tensor(self._adapt_learning_rate(batch, self.actor.output_distribution_params))
        terms["surrogate"], terms["value"] = self._ppo_loss(batch, values, log_prob, inputs.weight)
        if self.group_weights is not None:  # each critic's (unclipped) value loss, logged
            with torch.no_grad():
                per_group = (values.detach() - batch.returns).square().mean(0)
            terms.update({f"value_{name}": v for name, v in zip(self.cfg.reward_groups, per_group, strict=True)})
        terms["entropy"] = self.actor.output_entropy.mean()
        loss = terms["surrogate"] + self.value_loss_coef * terms["value"] - self.entropy_coef * terms["entropy"]

        if head.gate_weights is not None:  # eq. 7-9 (always logged, added unless the no-aux ablation)
            terms["balance"] = aux_losses.balance_loss(head.gate_weights)
            terms["diversity"] = aux_losses.diversity_loss(head.gate_weights)
            if cfg.use_aux_loss:
                loss = loss + cfg.lambda_balance * terms["balance"] + cfg.lambda_div * terms["diversity"]

        if l2c2:  # eq. 13 on s_hat between s_t and s_t+1, for the first M rows
            valid = inputs.next_valid[:m]
            # masked_l2c2 over all B rows when M = B; for M < B the same in expectation over the random M rows
            count = inputs.next_valid.float().sum().clamp_min(1.0) * (m / b)
            terms["l2c2_policy"] = _l2c2_sum(head.actions[:m], out.actions[b:b + m], valid) / count
            terms["l2c2_value"] = _l2c2_sum(values[:m], values_all[b:], valid) / count
            loss = loss + cfg.lambda_pi * terms["l2c2_policy"] + cfg.lambda_v * terms["l2c2_value"]

        if inputs.mirrored_actor is not None:  # the mirror loss on the first K rows: mu(M_o s) against M_a mu(s)
            k = inputs.mirrored_actor.shape[0]
            mirrored_out = out.actions[b + m:b + m + k]
            terms["mirror"] = mirror_disagreement(mirrored_out, self.mirror_actions(head.actions[:k]))
            loss = loss + cfg.lambda_mirror * terms["mirror"]

        if head.height is not None:  # eq. 3; only the estimator sees this gradient (estimate detached)
            terms["height_mse"] = (head.height - inputs.height).square().mean()
            loss = loss + terms["height_mse"]
        return loss, terms, head

    def _step(self, loss: torch.Tensor) -> None:
        optimizers = [self.optimizer, *([self.estimator_optimizer] if self.estimator_optimizer else [])]
        for opt in optimizers:
            opt.zero_grad()
        loss.backward()
        if self.actor_frozen:  # Adam skips a parameter without a gradient: no step, no moment update
            for p in self.actor.policy_parameters():
                p.grad = None
        if self.is_multi_gpu:
            self.reduce_parameters()  # averages actor (estimator included) and critic gradients
        for params in (self.actor.policy_parameters(), self.critic.parameters(), self.actor.estimator_parameters()):
            nn.utils.clip_grad_norm_(params, self.max_grad_norm)
        for opt in optimizers:
            opt.step()

    def _mini_batch_step(self, batch: RolloutStorage.Batch, inputs: ModelInputs) -> tuple[dict, HeadOutput]:
        with self._autocast():
            loss, terms, head = self._losses(batch, inputs)
        self._step(loss)
        return terms, head

    def _guarded_step(self, batch: RolloutStorage.Batch, inputs: ModelInputs) -> tuple[dict, HeadOutput]:
        """The first compiled step compiles (forward when called, backward in loss.backward()). If that fails (no
        C++ compiler, an inductor bug), warn, go eager for good and redo the step: no optimizer has stepped yet."""
        if not self._compile_unproven:
            return self._mini_batch_step(batch, inputs)
        learning_rate = self.learning_rate  # the adaptive-KL rule may already have moved it
        try:
            result = self._mini_batch_step(batch, inputs)
        except Exception as err:  # any compiler failure falls back to the eager path
            warnings.warn(f"torch.compile failed, the update runs eagerly: {type(err).__name__}: {err}", stacklevel=2)
            self._networks_fn = self._networks
            self.learning_rate = learning_rate
            for group in self.optimizer.param_groups:
                group["lr"] = learning_rate
            result = self._mini_batch_step(batch, inputs)
        self._compile_unproven = False
        return result

    def update(self) -> dict[str, float]:
        sums: dict[str, torch.Tensor] = {}
        gate_sum = None
        for batch, inputs in self._mini_batches():
            terms, head = self._guarded_step(batch, inputs)
            for key, value in terms.items():
                sums[key] = sums[key] + value.detach() if key in sums else value.detach().float()
            if head.gate_weights is not None:
                usage = head.gate_weights.detach().mean(0)
                gate_sum = usage if gate_sum is None else gate_sum + usage

        obs = self.storage.observations.flatten(0, 1)
        update_normalization(self.actor, obs)
        update_normalization(self.critic, obs)
        num_updates = self.num_learning_epochs * self.num_mini_batches
        self.gate_usage = gate_sum / num_updates if gate_sum is not None else None
        self.storage.clear()
        losses = {key: float(value) / num_updates for key, value in sums.items()}
        losses.update({key: float(value) for key, value in self._late_terms.items()})
        self._behaviour_weight, self._late_terms = None, {}
        return losses

    def save(self) -> dict:
        saved = super().save()
        if self.estimator_optimizer is not None:
            saved["estimator_optimizer_state_dict"] = self.estimator_optimizer.state_dict()
        return saved

    def load(self, loaded_dict: dict, load_cfg: dict | None = None, strict: bool = True) -> bool:
        result = super().load(loaded_dict, load_cfg, strict)
        if self.estimator_optimizer is not None and "estimator_optimizer_state_dict" in loaded_dict:
            self.estimator_optimizer.load_state_dict(loaded_dict["estimator_optimizer_state_dict"])
        return result
