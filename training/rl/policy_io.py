"""Inference checkpoint (`policy.pt`), its loader `load_policy`, ONNX export, and atomic checkpoint files.

`policy.pt` is small: the deterministic policy (normalizer + estimator + encoder + gate + experts), its PolicyCfg
and deployment metadata (joint names, Kp/Kd, default pose, action scale, observation layout, preset).
"""

from __future__ import annotations

import copy
import dataclasses
import json
import logging
import os
import pickle
import zipfile
from pathlib import Path
from typing import Any, NamedTuple

import torch

from fallrec.training.rl.policy import DeterministicPolicy, MoEActorModel, PolicyCfg

POLICY_FORMAT = "fallrec-policy"
TRAIN_FORMAT = "fallrec-train"
FORMAT_VERSION = 1

# Module paths before training/ was split into sim, rl and eval (issue 10). Checkpoints pickle objects by module
# path: a training checkpoint holds deep copies of the env's curriculum objects (curriculum.*, rewards.AdaptiveSigma,
# config.CurriculumCfg), so files written before the split name the old modules. read_checkpoint maps them.
OLD_MODULES = {
    **{f"fallrec.training.{m}": f"fallrec.training.sim.{m}" for m in (
        "bench", "config", "curriculum", "env", "latency", "randomization", "resets", "rewards", "robot",
        "rotations", "snapshot")},
    **{f"fallrec.training.{m}": f"fallrec.training.rl.{m}" for m in (
        "aux_losses", "bench_policy", "policy", "policy_io", "ppo", "presets", "train")},
    "fallrec.training.evaluate": "fallrec.training.eval.evaluate",
    "fallrec.training.eval_rollout": "fallrec.training.eval.rollout",
    "fallrec.training.eval_report": "fallrec.training.eval.report",
    "fallrec.training.metrics": "fallrec.training.eval.metrics",
    "fallrec.training.training_curves": "fallrec.training.eval.training_curves",
}


class _RemappingUnpickler(pickle.Unpickler):
    """Unpickler that finds classes pickled under a module path of OLD_MODULES at their new path."""

    def find_class(self, module: str, name: str) -> Any:
        return super().find_class(OLD_MODULES.get(module, module), name)


class remapping_pickle:  # lower case: it stands in for the `pickle` module
    """The `pickle_module` for torch.load: pickle, with OLD_MODULES remapped (torch subclasses `Unpickler`, and
    its legacy, non-zip format also calls `load`)."""

    Unpickler = _RemappingUnpickler
    Pickler = pickle.Pickler
    UnpicklingError = pickle.UnpicklingError
    dump = staticmethod(pickle.dump)

    @staticmethod
    def load(file, **kwargs) -> Any:
        return _RemappingUnpickler(file, **kwargs).load()


def torch_load(path: str | os.PathLike | Any, map_location: str | torch.device | None = "cpu") -> Any:
    """torch.load of a trusted fallrec file (full pickle, not weights_only), old module paths remapped."""
    return torch.load(path, map_location=map_location, weights_only=False, pickle_module=remapping_pickle)


class CheckpointError(RuntimeError):
    """A checkpoint file is missing, corrupt, of the wrong kind or does not match the expected model."""


class PolicyOutput(NamedTuple):
    actions: torch.Tensor  # (N, A) deterministic mean
    gate_weights: torch.Tensor | None  # (N, E); None for the mlp variant
    height_estimate: torch.Tensor  # (N,) m; NaN for the no-height variant


def atomic_save(obj: Any, path: str | os.PathLike) -> None:
    """torch.save to a temporary file in the same folder, then os.replace: a kill leaves old or new, never half."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with open(tmp, "wb") as f:
        torch.save(obj, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def read_checkpoint(path: str | os.PathLike, expected_format: str | tuple[str, ...],
                    map_location: str = "cpu") -> dict:
    """Load a fallrec checkpoint dict, turning every failure into a CheckpointError that says what is wrong.
    Several accepted formats: the caller dispatches on data["format"]."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    try:
        data = torch_load(path, map_location=map_location)
    except (pickle.UnpicklingError, zipfile.BadZipFile, EOFError, RuntimeError, ValueError) as err:
        raise CheckpointError(f"{path}: corrupt or truncated checkpoint ({type(err).__name__}: {err})") from err
    if not isinstance(data, dict) or "format" not in data:
        raise CheckpointError(f"{path}: not a fallrec checkpoint (no 'format' field)")
    accepted = (expected_format,) if isinstance(expected_format, str) else tuple(expected_format)
    if data["format"] not in accepted:
        raise CheckpointError(f"{path}: is a {data['format']!r} file, expected "
                              + " or ".join(repr(f) for f in accepted))
    if data.get("version") != FORMAT_VERSION:
        raise CheckpointError(f"{path}: format version {data.get('version')}, this code reads {FORMAT_VERSION}")
    return data


def load_state_checked(module: torch.nn.Module, state: dict, source: str) -> None:
    """load_state_dict that names missing, unexpected and wrongly shaped tensors."""
    own = module.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    shapes = [f"{k}: file {tuple(state[k].shape)} vs model {tuple(v.shape)}"
              for k, v in own.items() if k in state and state[k].shape != v.shape]
    if missing or unexpected or shapes:
        parts = [f"missing {missing[:5]}" if missing else "", f"unexpected {unexpected[:5]}" if unexpected else "",
                 f"shape mismatch {shapes[:5]}" if shapes else ""]
        raise CheckpointError(f"{source}: parameters do not match the model: {'; '.join(p for p in parts if p)}")
    module.load_state_dict(state)


def _cfg_from_dict(data: dict, source: str) -> PolicyCfg:
    names = {f.name for f in dataclasses.fields(PolicyCfg)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise CheckpointError(f"{source}: policy config has fields this code does not know: {unknown}")
    try:
        return PolicyCfg.from_dict(data)
    except (TypeError, ValueError) as err:
        raise CheckpointError(f"{source}: invalid policy config: {err}") from err


class InferencePolicy:
    """Deterministic policy for evaluation, the viewer and deployment (docs/interfaces.md)."""

    def __init__(self, module: DeterministicPolicy, metadata: dict) -> None:
        self.module = module.eval()
        self.metadata = metadata

    @property
    def num_experts(self) -> int:
        return self.module.num_experts

    @property
    def device(self) -> torch.device:
        return next(self.module.parameters()).device

    @torch.inference_mode()
    def act(self, policy_obs: torch.Tensor) -> PolicyOutput:
        obs = torch.as_tensor(policy_obs, dtype=torch.float32, device=self.device)
        if obs.dim() != 2 or obs.shape[1] != self.module.cfg.obs_dim:
            raise ValueError(f"policy_obs must be (N, {self.module.cfg.obs_dim}), got {tuple(obs.shape)}")
        actions, gate, height = self.module(obs)
        return PolicyOutput(actions, gate if self.num_experts else None, height)


def save_policy(path: str | os.PathLike, actor: MoEActorModel | DeterministicPolicy, metadata: dict) -> None:
    module = actor if isinstance(actor, DeterministicPolicy) else DeterministicPolicy.from_actor(actor)
    atomic_save(
        {
            "format": POLICY_FORMAT,
            "version": FORMAT_VERSION,
            "policy_cfg": dataclasses.asdict(module.cfg),
            "num_actions": module.num_actions,
            "state_dict": {k: v.detach().cpu() for k, v in module.state_dict().items()},
            "metadata": metadata,
        },
        path,
    )


def load_policy(path: str | os.PathLike, device: str = "cpu") -> InferencePolicy:
    data = read_checkpoint(path, POLICY_FORMAT)
    for key in ("policy_cfg", "num_actions", "state_dict", "metadata"):
        if key not in data:
            raise CheckpointError(f"{path}: policy checkpoint lacks {key!r}")
    cfg = _cfg_from_dict(data["policy_cfg"], str(path))
    module = DeterministicPolicy(cfg, int(data["num_actions"]))
    load_state_checked(module, data["state_dict"], str(path))
    return InferencePolicy(module.to(device), data["metadata"])


def export_onnx(path: str | os.PathLike, policy: DeterministicPolicy | InferencePolicy, metadata: dict) -> None:
    """ONNX graph obs (N, 540) -> actions (N, A), gate_weights (N, E), height (N,); metadata as JSON strings."""
    import onnx

    # the exporter warns about every torchvision op it cannot register; torchvision is not used here
    logging.getLogger("torch.onnx._internal.exporter._registration").setLevel(logging.ERROR)
    module = policy.module if isinstance(policy, InferencePolicy) else policy
    module = copy.deepcopy(module).to("cpu").eval()
    program = torch.onnx.export(  # the torch.export-based exporter (the TorchScript one is deprecated)
        module,
        (torch.zeros(2, module.cfg.obs_dim),),
        input_names=["obs"],
        output_names=["actions", "gate_weights", "height"],
        dynamic_shapes=({0: torch.export.Dim("batch")},),
        opset_version=18,
        dynamo=True,
        verbose=False,
    )
    model = program.model_proto
    props = {key: json.dumps(value) for key, value in metadata.items()}
    props["fallrec_metadata"] = json.dumps(metadata)
    onnx.helper.set_model_props(model, props)
    tmp = Path(path).with_name(f".{Path(path).name}.tmp{os.getpid()}")
    onnx.save(model, tmp)
    os.replace(tmp, path)
