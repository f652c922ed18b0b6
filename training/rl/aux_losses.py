"""Auxiliary losses: MoE load balancing (eq. 7), expert diversity (eq. 8-9) and L2C2 smoothness (eq. 13)."""

from __future__ import annotations

import math

import torch

LN2 = math.log(2.0)


def balance_loss(gate_weights: torch.Tensor) -> torch.Tensor:
    """Eq. 7: mean squared deviation of the batch-mean gate weights p_bar (E,) from uniform 1/E."""
    p_bar = gate_weights.float().mean(dim=0)
    return (p_bar - 1.0 / p_bar.numel()).square().mean()


def expert_assignment_distributions(gate_weights: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """(B, E) gate weights -> (E, B): row i is expert i's assignment distribution over the batch.

    Definition (the paper leaves it open): expert i's assignment distribution is the share of its total gate mass
    that each sample b of the mini-batch receives, q_i(b) = w_{b,i} / sum_b' w_{b',i}. Two experts whose gate
    weights rise and fall on the same samples have identical q (JSD 0: they are not specialised); experts that own
    disjoint sets of samples have disjoint q (JSD ln 2, the maximum). This is independent of how much total mass
    an expert gets, which is what the balance loss (eq. 7) controls.
    """
    w = gate_weights.float().t()
    return w / (w.sum(dim=1, keepdim=True) + eps)


def pairwise_jsd(dists: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """Eq. 8 for every pair of rows of (E, B) distributions -> (E, E) symmetric matrix in nats, in [0, ln 2]."""
    p = dists.unsqueeze(1)  # (E, 1, B)
    q = dists.unsqueeze(0)  # (1, E, B)
    m = 0.5 * (p + q)
    log_m = torch.log(m + eps)
    kl_pm = (p * (torch.log(p + eps) - log_m)).sum(-1)
    kl_qm = (q * (torch.log(q + eps) - log_m)).sum(-1)
    return (0.5 * (kl_pm + kl_qm)).clamp_min(0.0)


def mean_pairwise_jsd(gate_weights: torch.Tensor) -> torch.Tensor:
    """JSD averaged over all unordered expert pairs i < j."""
    jsd = pairwise_jsd(expert_assignment_distributions(gate_weights))
    n = jsd.shape[0]
    iu = torch.triu_indices(n, n, offset=1, device=jsd.device)
    return jsd[iu[0], iu[1]].mean()


def diversity_loss(gate_weights: torch.Tensor) -> torch.Tensor:
    """Eq. 9's L_div, penalising LOW divergence: ln 2 - mean pairwise JSD.

    ln 2 when all experts are assigned alike (e.g. a uniform gate), 0 when every pair of experts owns disjoint
    samples. The constant ln 2 only makes the loss non-negative; its gradient is that of -JSD.
    """
    return LN2 - mean_pairwise_jsd(gate_weights)


def interpolate_states(s: torch.Tensor, s_next: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """s_hat = s + (s_next - s) * u with one u ~ U(0, 1) per sample (Section IV-D)."""
    return s + (s_next - s) * u.view(-1, *([1] * (s.dim() - 1)))


def masked_l2c2(
    out: torch.Tensor, out_interp: torch.Tensor, valid: torch.Tensor
) -> torch.Tensor:
    """Mean over valid samples of ||f(s) - f(s_hat)||^2 (summed over output dims); 0 if none is valid."""
    sq = (out.float() - out_interp.float()).square().reshape(out.shape[0], -1).sum(-1)
    valid = valid.float()
    return (sq * valid).sum() / valid.sum().clamp_min(1.0)
