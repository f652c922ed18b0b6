"""Checkpoint averaging: the parameter mean of several training checkpoints of one lineage (stochastic weight
averaging, Izmailov et al., "Averaging Weights Leads to Wider Optima and Better Generalization", UAI 2018).

Why: around the 94-95 % plateau consecutive checkpoints of a fixed-learning-rate phase wander by up to 2 points
per 100 iterations while failing on mostly the same trials (docs/training.md); their mean sits inside the region
they wander in instead of at one random point of it.

The result is a training checkpoint (format fallrec-train): `fallrec-eval --checkpoint`, `fallrec-train --export`
and `--init-from` read it like any `model_<it>.pt`. Actor and critic are averaged (observation normalizers: mean
and variance averaged, std recomputed from the variance); the optimizer, counters, random state and env
curricula are the newest checkpoint's, and `averaged_from` lists the iterations that went in.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch

from fallrec.training.rl.policy_io import TRAIN_FORMAT, CheckpointError, atomic_save, read_checkpoint

AVERAGED_NETWORKS = ("actor_state_dict", "critic_state_dict")


def _networks_of(data: dict) -> dict:
    """The part of a run's settings that fixes the networks' shapes and meaning."""
    preset = data.get("run", {}).get("preset", {})
    return {"policy": preset.get("policy"), "critic_hidden": preset.get("critic_hidden")}


def _check_same_networks(first: dict, other: dict, first_path: str, other_path: str) -> None:
    if _networks_of(first) != _networks_of(other):
        raise CheckpointError(f"{other_path}: its networks are configured differently from {first_path}'s; "
                              "only checkpoints of one architecture can be averaged")
    for name in AVERAGED_NETWORKS:
        a, b = first["alg"][name], other["alg"][name]
        if set(a) != set(b) or any(a[k].shape != b[k].shape for k in a):
            raise CheckpointError(f"{other_path}: {name} does not match {first_path}'s tensors")


def mean_state_dict(states: list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """Element-wise mean of floating-point tensors; integer tensors (sample counts) from the last state.
    A normalizer's `_std` is recomputed as sqrt(mean `_var`), so it stays consistent with its variance."""
    out: dict[str, torch.Tensor] = {}
    for key, last in states[-1].items():
        if last.is_floating_point():
            out[key] = torch.stack([s[key].double() for s in states]).mean(0).to(last.dtype)
        else:
            out[key] = last.clone()
    for key in out:
        if key.endswith("._std") and key[: -len("_std")] + "_var" in out:
            out[key] = out[key[: -len("_std")] + "_var"].sqrt()
    return out


def average_checkpoints(paths: list[str | os.PathLike]) -> dict:
    """The averaged training checkpoint of `paths` (ordered by iteration; the newest supplies everything that is
    not a network parameter). Errors name the file: unreadable, of another kind, or of another architecture."""
    if len(paths) < 2:
        raise ValueError("averaging needs at least two checkpoints")
    loaded = [(str(p), read_checkpoint(p, TRAIN_FORMAT)) for p in paths]
    for path, data in loaded:
        if "alg" not in data or any(name not in data["alg"] for name in AVERAGED_NETWORKS):
            raise CheckpointError(f"{path}: training checkpoint without actor and critic parameters")
    loaded.sort(key=lambda item: item[1]["iteration"])
    first_path, first = loaded[0]
    for path, data in loaded[1:]:
        _check_same_networks(first, data, first_path, path)
    iterations = [data["iteration"] for _, data in loaded]
    if len(set(iterations)) != len(iterations):
        raise ValueError(f"the same iteration twice among the checkpoints: {iterations}")
    newest = loaded[-1][1]
    averaged = dict(newest)
    averaged["alg"] = dict(newest["alg"])
    for name in AVERAGED_NETWORKS:
        averaged["alg"][name] = mean_state_dict([data["alg"][name] for _, data in loaded])
    averaged["averaged_from"] = [{"path": path, "iteration": data["iteration"]} for path, data in loaded]
    return averaged


def write_average(paths: list[str | os.PathLike], out: str | os.PathLike) -> Path:
    """average_checkpoints(paths), written atomically to `out` (a .pt file; its folder is created)."""
    out = Path(out)
    if out.suffix != ".pt":
        raise ValueError(f"{out}: the averaged checkpoint is a file, name it <something>.pt")
    averaged = average_checkpoints(paths)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_save(averaged, out)
    return out
