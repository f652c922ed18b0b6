"""Function-preserving widening of the MoE experts (Net2WiderNet: Chen, Goodfellow and Shlens, "Net2Net:
Accelerating Learning via Knowledge Transfer", ICLR 2016).

Why: the `cpu` preset's experts are 64-32-16 wide (the paper's: 512-256-128) and its policy plateaus at 94-95 %
on a fixed set of hard draws. Training a wider policy from scratch repeats a 180 M-sample campaign; widening a
trained one starts the wider policy at exactly the trained one's actions.

Each new hidden unit copies a random old unit of the same expert and layer (its incoming weights and bias); the
outgoing weights of an old unit are split among it and its copies by random positive fractions that sum to 1.
ELU acts element-wise, so every copy computes the same activation and the layer above receives the same sum:
the widened network's output equals the old one's (to float rounding). Unequal fractions give the copies
different gradients, so they drift apart under training instead of staying tied.
"""

from __future__ import annotations

import torch

from fallrec.training.rl.policy_io import CheckpointError

PREFIX = "mlp.experts."


def _unit_map(old: int, new: int, gen: torch.Generator) -> torch.Tensor:
    """Index of the old unit each new unit copies: the old ones first, then random copies."""
    return torch.cat([torch.arange(old), torch.randint(0, old, (new - old,), generator=gen)])


def _split_fractions(mapping: torch.Tensor, old: int, gen: torch.Generator) -> torch.Tensor:
    """Per new unit, its share of its old unit's outgoing weights: positive, summing to 1 over the copies."""
    raw = 0.5 + torch.rand(len(mapping), generator=gen, dtype=torch.float64)  # in [0.5, 1.5): no share near 0
    totals = torch.zeros(old, dtype=torch.float64).index_add_(0, mapping, raw)
    return raw / totals[mapping]


def widen_expert_state(state: dict[str, torch.Tensor], num_experts: int, old_hidden: tuple[int, ...],
                       new_hidden: tuple[int, ...], gen: torch.Generator) -> dict[str, torch.Tensor]:
    """The actor state dict with its BatchedExperts widened from `old_hidden` to `new_hidden` (same depth, each
    layer at least as wide); every other tensor is unchanged."""
    if len(old_hidden) != len(new_hidden) or any(n < o for o, n in zip(old_hidden, new_hidden, strict=True)):
        raise ValueError(f"experts {tuple(old_hidden)} can only be widened layer by layer, not to {tuple(new_hidden)}")
    key_first_w, key_first_b = PREFIX + "first.weight", PREFIX + "first.bias"
    if key_first_w not in state:
        raise CheckpointError("widening needs batched experts (PolicyCfg.batched_experts), and an MoE policy")
    out = dict(state)
    first_w = state[key_first_w].view(num_experts, old_hidden[0], -1)  # (E, h0, in)
    first_b = state[key_first_b].view(num_experts, old_hidden[0])
    weights = [state[f"{PREFIX}weights.{i}"] for i in range(len(old_hidden))]  # (E, fan_in, fan_out)
    biases = [state[f"{PREFIX}biases.{i}"] for i in range(len(old_hidden))]   # (E, 1, fan_out)
    new_first_w, new_first_b = [], []
    new_weights = [[] for _ in weights]
    new_biases = [[] for _ in biases]
    for e in range(num_experts):
        maps = [_unit_map(o, n, gen) for o, n in zip(old_hidden, new_hidden, strict=True)]
        shares = [_split_fractions(m, o, gen) for m, o in zip(maps, old_hidden, strict=True)]
        new_first_w.append(first_w[e, maps[0]])
        new_first_b.append(first_b[e, maps[0]])
        for layer, (w, b) in enumerate(zip(weights, biases, strict=True)):
            rows = w[e, maps[layer]] * shares[layer][:, None].to(w.dtype)  # split the outgoing weights
            if layer + 1 < len(maps):  # the layer's outputs are hidden units that get copies too
                new_weights[layer].append(rows[:, maps[layer + 1]])
                new_biases[layer].append(b[e][:, maps[layer + 1]])
            else:
                new_weights[layer].append(rows)
                new_biases[layer].append(b[e])
    out[key_first_w] = torch.cat(new_first_w).contiguous()
    out[key_first_b] = torch.cat(new_first_b).contiguous()
    for layer in range(len(weights)):
        out[f"{PREFIX}weights.{layer}"] = torch.stack(new_weights[layer]).contiguous()
        out[f"{PREFIX}biases.{layer}"] = torch.stack(new_biases[layer]).contiguous()
    return out


def drop_optimizer_state(optimizer_state: dict, indices: set[int]) -> dict:
    """An optimizer state dict without the per-parameter state (Adam moments) of parameters `indices`: those
    start fresh, the others keep theirs."""
    return {**optimizer_state, "state": {k: v for k, v in optimizer_state["state"].items() if k not in indices}}
