"""PPO from rsl-rl-lib 5.5.1 plus the height-estimator MSE (eq. 3), MoE auxiliary loss (eq. 7-9) and L2C2 (eq. 13).

rsl-rl-lib has no auxiliary-loss hook, so `update()` is re-stated here: the surrogate, clipped value loss, entropy
bonus and adaptive-KL learning-rate rule are rsl_rl's `PPO.update` (pinned version), the extra terms are added to
the same backward pass. Rollout (`act`, `process_env_step`, `compute_returns`) is inherited unchanged.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from functools import partial

import torch
import torch.nn as nn
from rsl_rl.algorithms import PPO
from rsl_rl.models import MLPModel
from rsl_rl.storage import RolloutStorage
from tensordict import TensorDict

from fallrec.training.rl import aux_losses
from fallrec.training.rl.policy import HeadOutput, MoEActorModel, PolicyCfg
from fallrec.training.rl.presets import AlgoCfg

OBS_GROUPS = {"actor": ["policy"], "critic": ["critic"]}
HEIGHT_KEY = "height"  # obs group with the privileged base height (N, 1): the estimator's label


@dataclass
class L2C2Batch:
    """Mini-batch partner data for eq. 13: the next observation and whether (s_t, s_t+1) is one episode."""

    next_observations: TensorDict
    valid: torch.Tensor  # (B,) bool: transition t not terminal (not done) and s_t+1 stored in this rollout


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
        self.cfg = cfg
        # Fused Adam: one kernel per step instead of ~10 per parameter (the unfused step cost ~10% of an update).
        # The estimator has its own Adam at a fixed lr (eq. 3), so the adaptive-KL schedule does not move it.
        self.optimizer = torch.optim.Adam(
            [*self.actor.policy_parameters(), *self.critic.parameters()], lr=cfg.learning_rate, fused=True
        )
        est_params = self.actor.estimator_parameters()
        self.estimator_optimizer = torch.optim.Adam(est_params, lr=cfg.estimator_lr, fused=True) if est_params else None
        self.gate_usage: torch.Tensor | None = None  # (E,) mean gate weights over the last update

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
    ) -> MoEPPO:
        distribution = {"class_name": "rsl_rl.modules:GaussianDistribution", "init_std": policy_cfg.init_std}
        actor = MoEActorModel(obs, OBS_GROUPS, "actor", num_actions, policy_cfg, True, distribution)
        critic = MLPModel(obs, OBS_GROUPS, "critic", 1, critic_hidden, "elu", obs_normalization=True)
        storage = RolloutStorage("rl", num_envs, algo_cfg.num_steps_per_env, obs, [num_actions], device)
        return cls(actor.to(device), critic.to(device), storage, algo_cfg, device, multi_gpu_cfg)

    def _autocast(self) -> torch.autocast:
        return torch.autocast(torch.device(self.device).type, dtype=torch.bfloat16, enabled=self.use_mixed_precision)

    def act(self, obs: TensorDict) -> torch.Tensor:
        # Same precision as update(): the stored log-probs then match the update's first forward pass, so
        # bf16 rounding does not show up as spurious policy change in the PPO ratio.
        with self._autocast():
            return super().act(obs)

    def _mini_batches(self) -> Iterator[tuple[RolloutStorage.Batch, L2C2Batch]]:
        """rsl_rl's mini_batch_generator (same single permutation reused each epoch), plus L2C2 partners."""
        st = self.storage
        n_envs, total = st.num_envs, st.num_envs * st.num_transitions_per_env
        mb_size = total // self.num_mini_batches
        indices = torch.randperm(self.num_mini_batches * mb_size, device=self.device)
        obs = st.observations.flatten(0, 1)  # row t * N + n is step t of env n
        actions, values, returns = st.actions.flatten(0, 1), st.values.flatten(0, 1), st.returns.flatten(0, 1)
        old_log_prob, advantages = st.actions_log_prob.flatten(0, 1), st.advantages.flatten(0, 1)
        old_params = tuple(p.flatten(0, 1) for p in st.distribution_params)  # type: ignore[union-attr]
        rows = torch.arange(total, device=self.device)
        # s_t+1 of row r is row r + N; valid only if step t did not end the episode and t + 1 < T.
        next_valid = (st.dones.flatten(0, 1).squeeze(-1) == 0) & (rows < total - n_envs)
        for _ in range(self.num_learning_epochs):
            for i in range(self.num_mini_batches):
                idx = indices[i * mb_size : (i + 1) * mb_size]
                batch = RolloutStorage.Batch(
                    observations=obs[idx],
                    actions=actions[idx],
                    values=values[idx],
                    advantages=advantages[idx],
                    returns=returns[idx],
                    old_actions_log_prob=old_log_prob[idx],
                    old_distribution_params=tuple(p[idx] for p in old_params),
                )
                partner = L2C2Batch(obs[(idx + n_envs).clamp(max=total - 1)], next_valid[idx])
                yield batch, partner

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

    def _ppo_loss(self, batch: RolloutStorage.Batch, values: torch.Tensor, log_prob: torch.Tensor) -> tuple:
        """rsl_rl's clipped surrogate and (clipped) value loss."""
        ratio = torch.exp(log_prob - torch.squeeze(batch.old_actions_log_prob))
        adv = torch.squeeze(batch.advantages)
        surrogate = torch.max(-adv * ratio, -adv * torch.clamp(ratio, 1.0 - self.clip_param, 1.0 + self.clip_param))
        if self.use_clipped_value_loss:
            value_clipped = batch.values + (values - batch.values).clamp(-self.clip_param, self.clip_param)
            value_loss = torch.max((values - batch.returns).pow(2), (value_clipped - batch.returns).pow(2)).mean()
        else:
            value_loss = (batch.returns - values).pow(2).mean()
        return surrogate.mean(), value_loss

    def _losses(self, batch: RolloutStorage.Batch, partner: L2C2Batch) -> tuple[torch.Tensor, dict, HeadOutput]:
        """Total loss of one mini-batch, its named terms (logged) and the head's output on the batch."""
        cfg, terms = self.cfg, {}
        self.actor(batch.observations, stochastic_output=True)
        head = self.actor.last_output
        log_prob = self.actor.get_output_log_prob(batch.actions)
        values = self.critic(batch.observations).float()
        if self.desired_kl is not None and self.schedule == "adaptive":
            terms["kl"] = torch.tensor(self._adapt_learning_rate(batch, self.actor.output_distribution_params))
        terms["surrogate"], terms["value"] = self._ppo_loss(batch, values, log_prob)
        terms["entropy"] = self.actor.output_entropy.mean()
        loss = terms["surrogate"] + self.value_loss_coef * terms["value"] - self.entropy_coef * terms["entropy"]

        if head.gate_weights is not None:  # eq. 7-9 (always logged, added unless the no-aux ablation)
            terms["balance"] = aux_losses.balance_loss(head.gate_weights)
            terms["diversity"] = aux_losses.diversity_loss(head.gate_weights)
            if cfg.use_aux_loss:
                loss = loss + cfg.lambda_balance * terms["balance"] + cfg.lambda_div * terms["diversity"]

        if cfg.use_l2c2:  # eq. 13 on s_hat between s_t and s_t+1
            u = torch.rand(batch.observations.batch_size[0], device=self.device)
            s_hat = batch.observations.apply(partial(aux_losses.interpolate_states, u=u), partner.next_observations)
            mean_hat = self.actor(s_hat)  # deterministic mean; leaves the sampled distribution intact
            terms["l2c2_policy"] = aux_losses.masked_l2c2(head.actions, mean_hat, partner.valid)
            terms["l2c2_value"] = aux_losses.masked_l2c2(values, self.critic(s_hat), partner.valid)
            loss = loss + cfg.lambda_pi * terms["l2c2_policy"] + cfg.lambda_v * terms["l2c2_value"]

        if head.height is not None:  # eq. 3; only the estimator sees this gradient (estimate detached)
            target = batch.observations[HEIGHT_KEY].reshape(-1).float()
            terms["height_mse"] = (head.height - target).square().mean()
            loss = loss + terms["height_mse"]
        return loss, terms, head

    def _step(self, loss: torch.Tensor) -> None:
        optimizers = [self.optimizer, *([self.estimator_optimizer] if self.estimator_optimizer else [])]
        for opt in optimizers:
            opt.zero_grad()
        loss.backward()
        if self.is_multi_gpu:
            self.reduce_parameters()  # averages actor (estimator included) and critic gradients
        for params in (self.actor.policy_parameters(), self.critic.parameters(), self.actor.estimator_parameters()):
            nn.utils.clip_grad_norm_(params, self.max_grad_norm)
        for opt in optimizers:
            opt.step()

    def update(self) -> dict[str, float]:
        sums: dict[str, float] = {}
        gate_sum = None
        for batch, partner in self._mini_batches():
            with self._autocast():
                loss, terms, head = self._losses(batch, partner)
            self._step(loss)
            for key, value in terms.items():
                sums[key] = sums.get(key, 0.0) + float(value.detach())
            if head.gate_weights is not None:
                usage = head.gate_weights.detach().mean(0)
                gate_sum = usage if gate_sum is None else gate_sum + usage

        obs = self.storage.observations.flatten(0, 1)
        self.actor.update_normalization(obs)
        self.critic.update_normalization(obs)
        num_updates = self.num_learning_epochs * self.num_mini_batches
        self.gate_usage = gate_sum / num_updates if gate_sum is not None else None
        self.storage.clear()
        return {key: value / num_updates for key, value in sums.items()}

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
