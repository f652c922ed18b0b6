"""Training presets: one dataclass each. `paper` is Table II; `cpu` is the same method sized for 2 CPU cores;
ablations (Table III) are a base preset with one field flipped.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import json
from dataclasses import dataclass, field
from typing import Any

from fallrec.training.rl.host_preset import HOST_DESCRIPTION, HOST_OVERRIDES
from fallrec.training.rl.policy import PolicyCfg, PolicyHead
from fallrec.training.rl.policy_io import CheckpointError


@dataclass
class AlgoCfg:
    """PPO (rsl-rl-lib) plus the estimator, auxiliary and L2C2 terms. Defaults are Table II."""

    num_steps_per_env: int = 24
    num_learning_epochs: int = 5
    num_mini_batches: int = 4
    learning_rate: float = 1e-3
    schedule: str = "adaptive"
    desired_kl: float = 0.01
    gamma: float = 0.99
    lam: float = 0.95
    clip_param: float = 0.2
    max_grad_norm: float = 1.0
    value_loss_coef: float = 1.0
    entropy_coef: float = 0.01
    use_clipped_value_loss: bool = True
    estimator_lr: float = 1e-3  # eq. 3, its own Adam (not touched by the adaptive-KL schedule)
    lambda_balance: float = 0.03  # eq. 7
    lambda_div: float = 0.003  # eq. 8-9
    lambda_pi: float = 1.0  # eq. 13
    lambda_v: float = 0.1  # eq. 13
    use_aux_loss: bool = True
    use_l2c2: bool = True
    # Share of each mini-batch that eq. 13 is evaluated on (its first rows, a uniformly random subset). Below 1 the
    # L2C2 terms are scaled so that loss and gradient are the full-batch ones in expectation, with more variance.
    l2c2_fraction: float = 1.0
    bf16_autocast: bool = False  # autocast the update's forward/backward to bf16 (CPU AMX)
    # torch.compile (inductor) the actor and critic networks as the update calls them (fused elementwise ops).
    # Only speed: not part of a run's identity (a run may be resumed either way); eager if compiling fails.
    torch_compile: bool = False
    # Collect the next rollout while the update runs, with the networks from before it (overlap.py; the update
    # is then decoupled PPO, ppo.py). Part of a run's identity: it changes what a sample teaches, a little.
    overlap_collection: bool = False
    # Multi-critic PPO (critics.py, HoST): one critic per reward group of the env (its `reward_group_names`), the
    # advantage the weighted sum of the groups' normalized advantages. Empty: one critic on the summed reward.
    reward_groups: tuple[str, ...] = ()
    reward_group_weights: tuple[float, ...] = ()
    # L2C2's interpolation weight u ~ U(l2c2_u_low, 1) (eq. 13: 0). HoST's smoothness loss mixes s + u (s' - s)
    # with u ~ U(-1, 1) (its rsl_rl/algorithms/ppo.py `update`), so it also extrapolates back from s.
    l2c2_u_low: float = 0.0
    # The actor's observation normalizer stops learning once it has seen this many samples (rsl-rl's
    # EmpiricalNormalization `until`); None: it learns from every rollout. 0 keeps the statistics it starts with:
    # a warm start's, set from the clone's get-ups (rl/bc.py `fit`), so PPO moves the clone's weights, not the
    # coordinates its inputs arrive in. The critic's normalizer always learns.
    actor_normalizer_until: int | None = None
    # Critic warm-up: iterations 1..K of a run (counted from iteration 0, a warm start's) update the critic and the
    # height estimator only; the actor acts as it started and the adaptive-KL rule holds the learning rate. A
    # clone's first PPO updates otherwise follow the advantages of a fresh critic.
    actor_warmup_iterations: int = 0
    # Mirror loss (ppo.py; not in the paper): weight of Huber(mu(M_o s) - M_a mu(s)), the policy's disagreement
    # with its own left-right mirror image, on mirror_fraction of each mini-batch. 0: off.
    lambda_mirror: float = 0.0
    mirror_fraction: float = 0.25

    def __post_init__(self) -> None:
        for name, may_be_none in (("actor_normalizer_until", True), ("actor_warmup_iterations", False)):
            value = getattr(self, name)
            if value is None and may_be_none:
                continue
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"AlgoCfg.{name} must be a count >= 0{' or None' if may_be_none else ''}, "
                                 f"got {value!r}")
        self.reward_groups = tuple(self.reward_groups)  # a saved config's JSON lists
        self.reward_group_weights = tuple(float(w) for w in self.reward_group_weights)
        if len(self.reward_groups) != len(self.reward_group_weights):
            raise ValueError(f"AlgoCfg: {len(self.reward_groups)} reward groups but "
                             f"{len(self.reward_group_weights)} weights")


@dataclass
class Preset:
    name: str
    num_envs: int
    policy: PolicyCfg = field(default_factory=PolicyCfg)
    algo: AlgoCfg = field(default_factory=AlgoCfg)
    critic_hidden: tuple[int, ...] = (512, 256, 128)
    # Dotted EnvCfg field -> value, applied on top of EnvCfg() (e.g. {"rewards.use_phi": False}).
    env_overrides: dict[str, Any] = field(default_factory=dict)
    save_interval: int = 50  # K: checkpoint every K iterations (a resumed run loses at most K)
    # Start a fresh run with each robot at a random point of its first episode (rsl-rl's init_at_random_ep_len),
    # so time-outs are spread out instead of every robot resetting in the same step.
    random_initial_episode_time: bool = True
    iterations: int = 3000


# Every training preset runs 1/8 of its robots on the real task (fallen starts, no aids): Train/unassisted_success.
TRAINING_ENV = {"probe_fraction": 0.125}


def _paper() -> Preset:
    return Preset(name="paper", num_envs=4096, env_overrides=dict(TRAINING_ENV))


def _cpu() -> Preset:
    # Same architecture and losses, only sizes change: fewer envs, narrower experts / critic / estimator, two
    # PPO epochs. Why: the update is compute-bound on 2 cores. Per sample and epoch (actor twice for L2C2,
    # forward + backward) the 128-64-32 experts cost ~7 MFLOP and ran at 0.6k samples/s end to end; the
    # 541 -> 6 x width first expert layer dominates, so width 64 and 2 epochs cut the update ~4x.
    # Throughput (issue 9, docs/training.md "Overlapped collection"): the next rollout is collected beside the
    # update, and L2C2 (eq. 13) is evaluated on half of each mini-batch (the same loss in expectation); together
    # ~1.2x the samples/s of the sequential whole-batch update, with the same learning-ladder curves. (A quarter
    # learned less in one earlier probe: assisted rising 86 % vs 47 % after 70 iterations.)
    return Preset(
        name="cpu",
        num_envs=512,
        policy=PolicyCfg(expert_hidden=(64, 32, 16), estimator_hidden=(64, 32), encoder_channels=16),
        algo=AlgoCfg(num_learning_epochs=2, bf16_autocast=False, overlap_collection=True, l2c2_fraction=0.5),
        critic_hidden=(128, 64, 32),
        env_overrides=dict(TRAINING_ENV),
        save_interval=50,
    )


BASES = {"paper": _paper, "cpu": _cpu}

NUM_ACTIONS = 10  # biped10's joints: the actor's output size in parameter counts


def _mlp_parameters(in_dim: int, hidden: tuple[int, ...], out_dim: int) -> int:
    dims = (in_dim, *hidden, out_dim)
    return sum(a * b + b for a, b in zip(dims[:-1], dims[1:], strict=False))


def actor_parameters(policy: PolicyCfg, num_actions: int = NUM_ACTIONS) -> int:
    """Parameters of the actor network (PolicyHead: estimator, encoder, gate, experts or the one MLP)."""
    return sum(p.numel() for p in PolicyHead(policy, num_actions).parameters())


def matched_mlp_hidden(preset: Preset) -> tuple[int, ...]:
    """Hidden sizes of one MLP, shaped like an expert of `preset` (widths in the same ratios), whose actor has as
    many parameters as the preset's MoE actor: the fair `w/o MoE` row (the `mlp` row keeps one expert's size)."""
    moe = dataclasses.replace(preset.policy, kind="moe")
    mlp = dataclasses.replace(preset.policy, kind="mlp")
    in_dim = mlp.obs_dim + int(mlp.use_height)
    target = actor_parameters(moe) - (actor_parameters(mlp) - _mlp_parameters(in_dim, mlp.expert_hidden, NUM_ACTIONS))
    ratios = [h / moe.expert_hidden[0] for h in moe.expert_hidden]

    def widths(w: int) -> tuple[int, ...]:
        return tuple(max(1, round(w * r)) for r in ratios)

    best = min(range(moe.expert_hidden[0], 64 * moe.expert_hidden[0] + 1),
               key=lambda w: abs(_mlp_parameters(in_dim, widths(w), NUM_ACTIONS) - target))
    return widths(best)


# Ablations of Table III: description and the fields they flip (dotted paths into Preset; "env.<field>" paths
# go to env_overrides and are applied to EnvCfg by the trainer).
ABLATIONS: dict[str, tuple[str, dict[str, Any]]] = {
    "mlp": ("w/o MoE: one MLP on [h_hat, history]", {"policy.kind": "mlp"}),
    # A value may be a function of the base preset: the hidden sizes that match the base's MoE parameter count.
    "mlp-wide": ("w/o MoE at the MoE actor's parameter count: one wider MLP on [h_hat, history]",
                 {"policy.kind": "mlp", "policy.expert_hidden": matched_mlp_hidden}),
    "experts2": ("2 experts", {"policy.num_experts": 2}),
    "experts4": ("4 experts", {"policy.num_experts": 4}),
    "experts8": ("8 experts", {"policy.num_experts": 8}),
    "no-height": ("w/o height estimator", {"policy.use_height": False}),
    "no-cnn": ("w/o CNN encoder (gate sees the newest frame)", {"policy.use_cnn": False}),
    "no-aux": ("w/o auxiliary loss (eq. 7-9)", {"algo.use_aux_loss": False}),
    "no-phi": ("w/o time-based shaping phi(t)", {"env.rewards.use_phi": False}),
    "no-adaptive": ("w/o adaptive sigma (fixed)", {"env.rewards.adaptive_sigma": False}),
}
# Training routes (issue 12, item 4): other ways to make the get-up reachable, built on a base the same way.
ROUTES: dict[str, tuple[str, dict[str, Any]]] = {
    "reverse": ("reverse curriculum on recorded planner get-ups (assets/getups), no assist force",
                {"env.getup_starts.fraction": 0.3, "env.curriculum.assist_force": False}),
}
# Other methods of Table III's baselines, on our robot and env.
BASELINE_METHODS: dict[str, tuple[str, dict[str, Any]]] = {"host": (HOST_DESCRIPTION, HOST_OVERRIDES)}
VARIANTS = {**BASELINE_METHODS, **ABLATIONS, **ROUTES}
# Stages continue a trained run with changed settings from one of its checkpoints
# (`fallrec-train --init-from CHECKPOINT --stage NAME`); the new run's preset is the parent's plus these.
STAGES: dict[str, tuple[str, dict[str, Any]]] = {
    # Why: the campaign's policy gets up but then falls back in 15-20 % of trials (fallrec-eval's outcomes), and
    # about half of its training episodes end that way. A fall after standing costs ~1 s of standing reward on
    # top of what it forgoes, and half-size policy steps with a smaller entropy bonus let it settle.
    "polish": ("for a run that already gets up: a fall after standing costs 10, desired KL 0.005, entropy 0.0025",
               {"env.termination.fall_penalty": 10.0, "algo.desired_kl": 0.005, "algo.entropy_coef": 0.0025}),
    # Why: the polished policy's remaining failures are robots stuck still under the hardest randomization draws
    # (CoM offset, payload; fallrec-eval's outcomes: ~7 % never stand), which uniform sampling shows it rarely.
    "stuck-replay": ("half of the fallen starts replay a recent stuck one (same pose, posture and randomization)",
                     {"env.stuck_replay.fraction": 0.5}),
    # Why: consecutive checkpoints of the stuck-replay runs swing by 4-6 points (never-stood 5-11 %) with the
    # adaptive-KL rate moving between 4e-4 and 2e-3; small fixed steps to settle a policy that already stands.
    "anneal": ("a fixed learning rate of 1e-4 (instead of the adaptive-KL rule)",
               {"algo.schedule": "fixed", "algo.learning_rate": 1e-4}),
    # Why: the trained std sits at its upper bound (0.8 while lying, 0.24 upright), so PPO optimizes a very noisy
    # policy while fallrec-eval runs its mean. Sampling the shipped 9700 at its training noise got 80.3 % on the
    # selection trials (16.7 % fell after standing), at a quarter of it 95.25 %, its mean 95.33 %: the noise
    # decides which stalls and falls training sees. Half the noise bound trains closer to the evaluated policy.
    "quiet": ("action noise bound halved: std at most 0.4 (0.12 upright) instead of 0.8 (0.24)",
              {"policy.std_range": (0.05, 0.4), "policy.init_std": 0.4}),
    # Why (issue 23): the shipped policy gets up on 15 deg in 20.7 % of trials and from `arbitrary` starts in 88 %.
    # In training 30 % of the robots stood on a slope uniform in 0-15 deg and 10 % of the resets were twisted.
    # The first version of this stage (60 % on 0-20 deg, run to 10700 in runs/slopes: its 15 deg checks stayed at
    # 22-24 %) kept the lineage's stuck replay at half the fallen starts, and a replayed start takes its record's
    # physical parameters, slope included, while only flat-ground starts are recorded (env._record_stuck): so only
    # 13.5 % of its episodes were a fallen posture on a slope, 5 % on one steeper than 13 deg. Here three in four
    # robots stand on 5-20 deg on every heading (the probe slice stays flat), a fifth of the fallen starts replay a
    # flat stuck one, fewer start standing or crouched, a fifth are `arbitrary`: 36 % of the episodes are a fallen
    # posture on a slope, 17 % steeper than 13 deg. A new skill, so the adaptive-KL rate again (desired KL 0.005,
    # polish's): from quiet 10000 at the fixed 1e-4 of `anneal`, 100 iterations on 2048 robots changed nothing.
    "slopes": ("75 % of the robots on slopes of 5-20 deg (was 30 % on 0-15), stuck replay on a fifth of the "
               "fallen starts (was half, flat ones only), 20 % twisted (`arbitrary`) starts, adaptive-KL rate",
               {"env.terrain.slope_fraction": 0.75, "env.terrain.slope_deg": (5.0, 20.0),
                "env.stuck_replay.fraction": 0.2, "env.resets.arbitrary_fraction": 0.2,
                "env.resets.crouch_fraction": 0.1, "env.resets.stand_fraction": 0.1,
                "algo.schedule": "adaptive"}),
    # Why (issue 26): after the first stand the shipped policy's feet travel 15-20 cm in quick catch steps; in
    # stage III no reward term sees foot motion (rewards.py, standing_foot_speed). At 1.5 m/s of one foot the cost
    # is 0.05 * 40 * 2.25 = 4.5 per second against the stability group's 9 for standing still.
    "smooth": ("stage III pays -40 x the feet's squared horizontal speed (catch steps after standing), "
               "adaptive-KL learning rate",
               {"env.rewards.term_weight_overrides": {"standing_foot_speed": -40.0}, "algo.schedule": "adaptive"}),
    # Why (issue 26): the catch steps are a split closing. The shipped policy first meets the stand criteria with
    # its feet 42 cm apart (median; 19 cm 0.1 s later, 13 cm at 1 s: tools/catch_steps), its base already within
    # 5 % of its target height; `smooth`'s price starts at that moment and left the split alone. Here the feet
    # pay for every metre beyond 20 cm apart, in proportion to how far the base has risen from stage II to III:
    # at a 42 cm split 0.05 * 500 * 0.22 = 5.5 per second, against the stability group's 9 for standing still.
    "stance": ("the feet pay -500 per metre beyond 20 cm apart as the base rises (rising in a split), "
               "adaptive-KL learning rate",
               {"env.rewards.term_weight_overrides": {"stance_width": -500.0}, "algo.schedule": "adaptive"}),
    # Why (issue 22): runs/bc-warmup gets up from a right-side fall in 79.3 % of the report trials and from a
    # left-side one in 90.9 % (18.7 % against 6.1 % never stood), on a robot that is its own mirror image; the
    # shipped policy has 96.8 / 97.4 %. The mirror loss (ppo.py) makes each side's get-up the other's teacher.
    # At weight 1 (squared then) runs/bc-warmup's policy lost every get-up in 30 iterations: the mirror term set the
    # update. 0.01 on the Huber distance starts at ~0.2 against a surrogate of ~0.01 and falls as the sides agree.
    "mirror": ("the policy's disagreement with its left-right mirror image costs 0.01 x Huber(mu(M_o s) - M_a mu(s)) "
               "(ppo.py, sim/mirror.py)",
               {"algo.lambda_mirror": 0.01}),
}


def parse_override(text: str) -> tuple[str, Any]:
    """'FIELD=VALUE' (a command line's --set) -> (dotted field path, value as a Python literal, else a string)."""
    path, sep, raw = text.partition("=")
    if not sep or not path:
        raise argparse.ArgumentTypeError(f"expected FIELD=VALUE, got {text!r}")
    if raw.lower() in ("true", "false"):  # JSON/shell spelling of a bool
        return path, raw.lower() == "true"
    try:
        return path, ast.literal_eval(raw)
    except (ValueError, SyntaxError):
        return path, raw  # a bare string


def apply_overrides(preset: Preset, overrides: dict[str, Any]) -> None:
    """Set dotted fields; a callable value is called with the preset first (ABLATIONS' mlp-wide)."""
    for path, value in overrides.items():
        if callable(value):
            value = value(preset)
        if path.startswith("env."):
            preset.env_overrides[path.removeprefix("env.")] = value
            continue
        *parents, leaf = path.split(".")
        target = preset
        for part in parents:
            target = getattr(target, part)
        if not hasattr(target, leaf):
            raise ValueError(f"preset has no field {path!r}")
        setattr(target, leaf, _checked_value(path, getattr(target, leaf), value))


def _checked_value(path: str, current: Any, value: Any) -> Any:
    """`value` in the type of the field it replaces (an int for a float field is widened); else a clear error."""
    if isinstance(current, bool) or isinstance(value, bool):
        ok = isinstance(current, bool) and isinstance(value, bool)
    elif isinstance(current, float) and isinstance(value, int):
        return float(value)
    else:
        ok = current is None or isinstance(value, type(current))
    if not ok:
        raise ValueError(f"{path} is a {type(current).__name__} (now {current!r}); got {value!r}")
    return value


def preset_names() -> list[str]:
    """Valid names: the bases, and each ablation or route on each base as `<variant>` (on cpu) or
    `<base>/<variant>`."""
    return [*BASES, *VARIANTS, *(f"{b}/{a}" for b in BASES for a in VARIANTS)]


def get_preset(name: str) -> Preset:
    """Resolve a preset name. A bare ablation or route name builds on `cpu`, the preset the shipped policy uses."""
    base_name, _, ablation = name.rpartition("/") if "/" in name else ("", "", name)
    if not base_name and ablation in BASES:
        return BASES[ablation]()
    base_name = base_name or "cpu"
    if base_name not in BASES or ablation not in VARIANTS:
        raise ValueError(f"unknown preset {name!r}; valid presets: {', '.join(preset_names())}")
    preset = BASES[base_name]()
    apply_overrides(preset, VARIANTS[ablation][1])
    preset.name = name if "/" in name else f"{base_name}/{ablation}"
    return preset


def staged_preset(parent: Preset, stage: str) -> Preset:
    """The parent run's preset with a stage's overrides, named '<parent>+<stage>'."""
    if stage not in STAGES:
        raise ValueError(f"unknown stage {stage!r}; valid stages: {', '.join(STAGES)}")
    preset = preset_from_dict(preset_to_dict(parent))
    apply_overrides(preset, STAGES[stage][1])
    preset.name = f"{parent.name}+{stage}"
    return preset


def preset_to_dict(preset: Preset) -> dict[str, Any]:
    return dataclasses.asdict(preset)


def preset_from_dict(data: dict[str, Any]) -> Preset:
    data = dict(data)
    policy = PolicyCfg.from_dict(data.pop("policy"))
    algo = AlgoCfg(**data.pop("algo"))
    data["critic_hidden"] = tuple(data["critic_hidden"])
    return Preset(policy=policy, algo=algo, **data)


def describe_presets() -> str:
    lines = ["paper: Table II (4096 envs, 6 experts 512-256-128)", "cpu: same method sized for 2 CPU cores"]
    lines += [f"{n}: {d} (on cpu; '<base>/{n}' for another base)" for n, (d, _) in VARIANTS.items()]
    lines += ["", "stages (--init-from CHECKPOINT --stage NAME):"]
    lines += [f"{n}: {d}" for n, (d, _) in STAGES.items()]
    return "\n".join(lines)


# AlgoCfg fields that change only speed, not what is learned: left out of a run's identity (resume either way).
SPEED_ONLY_ALGO_FIELDS = ("torch_compile",)
# AlgoCfg fields added after runs were started, with the value such runs used: an older config reads as that.
ADDED_ALGO_FIELDS = {"l2c2_fraction": 1.0, "overlap_collection": False, "reward_groups": (),
                     "reward_group_weights": (), "l2c2_u_low": 0.0, "actor_normalizer_until": None,
                     "actor_warmup_iterations": 0, "lambda_mirror": 0.0, "mirror_fraction": 0.25}


def preset_identity(preset: Preset) -> dict[str, Any]:
    """The preset as a run's identity: what a resumed run must match (not save_interval, iterations, speed knobs)."""
    identity = {k: v for k, v in preset_to_dict(preset).items() if k not in ("save_interval", "iterations")}
    identity["algo"] = {k: v for k, v in identity["algo"].items() if k not in SPEED_ONLY_ALGO_FIELDS}
    return identity


def with_added_fields(run: dict) -> dict:
    """A saved run config with the AlgoCfg fields it predates filled in (their value for such runs)."""
    algo = run.get("preset", {}).get("algo")
    if not isinstance(algo, dict) or all(k in algo for k in ADDED_ALGO_FIELDS):
        return run
    return {**run, "preset": {**run["preset"], "algo": {**ADDED_ALGO_FIELDS, **algo}}}


def saved_preset(run: Any, source: Any) -> Preset:
    """The preset a checkpoint's run settings record (with the fields they predate filled in); `source` names the
    checkpoint in the error when there are none."""
    if not isinstance(run, dict) or "preset" not in run:
        raise CheckpointError(f"{source}: no run settings in this checkpoint")
    return preset_from_dict(with_added_fields(run)["preset"])


def as_json(value: Any) -> Any:
    """`value` as it reads back from JSON (tuples -> lists, other objects -> str): how configs are compared."""
    return json.loads(json.dumps(value, default=str))


def config_diff(saved: Any, current: Any, labels: tuple[str, str] = ("run has", "now")) -> list[str]:
    """'path: <labels[0]> A, <labels[1]> B' for every leaf that differs between two nested dicts (after a JSON
    round trip); a key on one side only reads as '<missing>' on the other."""
    def walk(a: Any, b: Any, prefix: str) -> list[str]:
        if isinstance(a, dict) and isinstance(b, dict):
            return [d for key in sorted(set(a) | set(b))
                    for d in walk(a.get(key, "<missing>"), b.get(key, "<missing>"), f"{prefix}{key}.")]
        return [] if a == b else [f"{prefix[:-1] or 'value'}: {labels[0]} {a!r}, {labels[1]} {b!r}"]

    return walk(as_json(saved), as_json(current), "")
