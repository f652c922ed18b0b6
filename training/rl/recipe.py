"""Training recipes: an ordered list of phases that one `fallrec-train --recipe NAME` runs unattended.

A recipe is a TOML file (training/rl/recipes/<name>.toml, or any path). Each phase names its settings (a base
preset, stages applied in order, then `set` fields), its number of robots and how long it runs: an iteration cap,
and optionally an end condition: on the trainer's check of the mean policy (rl/check.py, `check = {...}`), or on
Train/unassisted_success (the probe slice, sampled actions). Phases continue one run: the same networks, optimizer,
normalizers, curricula and random streams, in one run directory, with iterations counted across phases.

    description = "..."
    preset = "cpu"                     # the base preset of every phase
    set = { "algo.l2c2_fraction" = 0.25 }   # fields every phase sets first (optional)
    max_samples = 50_000_000           # a sample budget (optional): the run ends once another iteration would
                                       # pass it, in whichever phase it is (PhaseProgress.budget_spent)

    check = { every = 100, trials = 256 }   # optional: the mean policy on fixed unassisted trials (rl/check.py)

    [warm_start]                       # optional: clone the planner before phase 1 (WarmStart, rl/bc.py)
    robots = 192
    seconds = 6.0

    [[phases]]
    name = "learn"
    num_envs = 512
    iterations = 4000                  # the cap
    stages = ["quiet"]                 # rl/presets.py STAGES, applied in order
    set = { "algo.overlap_collection" = true }   # then the phase's own fields
    end_when = { check_success = 0.5 }  # or check_plateau = 3, or unassisted_success = 0.5 (EndCondition)

`extends = "default"` starts from another recipe's fields and replaces those the file sets. The whole recipe is
copied into the run's config.json, so a resumed run follows the recipe it started with even if
the file changed; every checkpoint holds the phase it was in (PhaseProgress). `with_base` runs a recipe's phases on
another base preset (`fallrec-train --recipe R --preset P`, Table III's rows in table3.py); the phases' presets are
then named `<recipe>:<phase>@<base>`, so that a row's checkpoints and policy say which base they trained on.
"""

from __future__ import annotations

import argparse
import dataclasses
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fallrec.training.rl.check import CheckCfg
from fallrec.training.rl.presets import Preset, apply_overrides, get_preset, preset_identity, staged_preset

RECIPE_DIR = Path(__file__).resolve().parent / "recipes"
DEFAULT_RECIPE = "bc"
# Settings that serve a cloned actor only (docs/training.md, "Critic warm-up"): the critic trains alone first, and
# the actor's observation normalizer keeps the clone's statistics. From fresh networks they would freeze a random
# actor and leave its inputs unnormalized, so a recipe that starts without its clone drops them (from_fresh_networks).
CLONE_START_FIELDS = ("algo.actor_warmup_iterations", "algo.actor_normalizer_until")


class RecipeError(ValueError):
    """A recipe that cannot run: unknown field, stage or preset, a bad length or condition."""


@dataclass(frozen=True)
class EndCondition:
    """When a phase ends before its cap; exactly one of the three rules, counted from the phase's
    `min_iterations`-th iteration:

    - `check_success`: the first check (rl/check.py: the mean policy, fixed unassisted trials) with at least this
      success ends the phase;
    - `check_plateau = k`: the phase ends at a check where the mean of its last k checks is not above the mean of
      the k before them by `min_gain` (a plateau of what fallrec-eval measures; needs 2k checks, so a phase runs
      at least 2k checks' iterations past min_iterations). Means over windows, not the best single check: one
      check swings by several points (256 trials, and the policy moves between checkpoints), and the first checks
      of a phase that trades one failure for another (polish) may sit above its next ones. With `plateau_min` a
      plateau counts only once the mean of the last k checks reaches it: a run that has not learned the task yet
      (checks at 0 %) is flat too, and should not go on to the next phase for it;
    - `unassisted_success`: Train/unassisted_success (the probe robots' success over their last 256 episodes,
      sampled actions) has been at least this for `hold_iterations` iterations in a row.

    The check rules need the recipe's `check`."""

    unassisted_success: float | None = None
    hold_iterations: int = 10
    min_iterations: int = 0
    check_success: float | None = None
    check_plateau: int | None = None
    min_gain: float = 0.01
    plateau_min: float = 0.0

    @property
    def needs_check(self) -> bool:
        return self.check_success is not None or self.check_plateau is not None


@dataclass(frozen=True)
class Phase:
    name: str
    iterations: int                    # at most this many iterations
    num_envs: int | None = None        # None: the base preset's
    stages: tuple[str, ...] = ()
    set: dict[str, Any] = field(default_factory=dict)
    end_when: EndCondition | None = None


@dataclass(frozen=True)
class WarmStart:
    """Before phase 1 of a new run: the privileged planner's get-ups recorded in phase 1's training env and
    cloned into its actor (rl/bc.py `record` and `fit`, the run's seed), kept in <out>/warm_start/; phase 1
    starts from the clone. A run killed in between reuses what is there on --resume."""

    robots: int
    seconds: float
    hold_s: float = 1.0
    epochs: int = 30


@dataclass(frozen=True)
class Recipe:
    name: str
    preset: str
    phases: tuple[Phase, ...]
    description: str = ""
    set: dict[str, Any] = field(default_factory=dict)  # applied to every phase, before its stages
    max_samples: int | None = None     # sample budget: the run ends before an iteration that would pass it
    rebased: bool = False              # `preset` is not the recipe file's (with_base): names carry it
    warm_start: WarmStart | None = None  # a behaviour-cloning start before phase 1 (optional)
    check: CheckCfg | None = None      # the trainer's check of the mean policy (optional; rl/check.py)

    def phase_preset(self, index: int) -> Preset:
        """The settings phase `index` trains under: the base preset, the recipe's `set` fields, the phase's stages in
        order, then the phase's `set` fields."""
        phase = self.phases[index]
        preset = get_preset(self.preset)
        apply_overrides(preset, dict(self.set))
        for stage in phase.stages:
            preset = staged_preset(preset, stage)
        apply_overrides(preset, dict(phase.set))
        preset.name = f"{self.name}:{phase.name}" + (f"@{self.preset}" if self.rebased else "")
        return preset

    def from_fresh_networks(self) -> Recipe:
        """This recipe without its warm start and without the settings that only serve a clone
        (CLONE_START_FIELDS): for a preset the planner cannot be recorded for (Table III's host row)."""
        def drop(fields: dict[str, Any]) -> dict[str, Any]:
            return {k: v for k, v in fields.items() if k not in CLONE_START_FIELDS}

        return dataclasses.replace(self, warm_start=None, set=drop(self.set),
                                   phases=tuple(dataclasses.replace(p, set=drop(p.set)) for p in self.phases))

    def phase_envs(self, index: int) -> int:
        return self.phases[index].num_envs or get_preset(self.preset).num_envs

    def iteration_samples(self, index: int, world_size: int = 1) -> int:
        """Samples one iteration of phase `index` collects (robots x steps per robot, over all processes)."""
        return self.phase_envs(index) * self.phase_preset(index).algo.num_steps_per_env * world_size

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @property
    def total_iterations(self) -> int:
        return sum(p.iterations for p in self.phases)

    def with_base(self, preset: str | None = None, max_samples: int | None = None) -> Recipe:
        """This recipe on another base preset and/or with a sample budget, checked as a loaded recipe is."""
        data = self.to_dict()
        if preset is not None:
            data.update(preset=preset, rebased=True)
        if max_samples is not None:
            data["max_samples"] = max_samples
        return recipe_from_dict(data, self.name)

    def with_budget(self, max_samples: int | None) -> Recipe:
        """This recipe with another sample budget; None: none (the phases' caps and rules end it)."""
        return dataclasses.replace(self, max_samples=None) if max_samples is None else self.with_base(
            max_samples=max_samples)


@dataclass
class PhaseProgress:
    """Where a recipe run is; stored in every checkpoint. `held`: iterations in a row the probe rule held;
    `checks`: the phase's checks as [iteration, success]."""

    recipe: str
    index: int
    name: str
    start_iteration: int
    held: int = 0
    done: bool = False
    budget_spent: bool = False  # ended by the recipe's sample budget (no phase after it runs)
    checks: list = field(default_factory=list)

    def advance(self, phase: Phase, iteration: int, unassisted_success: float | None,
                check_success: float | None = None) -> bool:
        """Account for completed iteration `iteration` (and its check's success, if one ran after it); True (and
        `done`) when the phase ends with it."""
        cond = phase.end_when
        ran = iteration - self.start_iteration
        if check_success is not None:
            self.checks.append([iteration, check_success])
        if cond is not None and ran >= cond.min_iterations:
            if cond.unassisted_success is not None:
                met = unassisted_success is not None and unassisted_success >= cond.unassisted_success
                self.held = self.held + 1 if met else 0
                self.done |= self.held >= cond.hold_iterations
            self.done |= self._check_rule_met(cond, check_success)
        if iteration >= self.start_iteration + phase.iterations:
            self.done = True
        return self.done

    def _check_rule_met(self, cond: EndCondition, check_success: float | None) -> bool:
        """Whether a check rule ends the phase at a check with this success (already in `checks`); None: no check
        ran at this iteration."""
        if check_success is None:
            return False
        if cond.check_success is not None and check_success >= cond.check_success:
            return True
        if cond.check_plateau is None:
            return False
        gain = self.window_gain(cond)
        return gain is not None and gain < cond.min_gain and self.window_mean(cond) >= cond.plateau_min

    def over(self, phase: Phase, iteration: int) -> bool:
        """Whether the phase, at its checkpoint at `iteration`, is over under `phase`'s cap and end rule: `done`
        read again from what the phase stored (its checks, the probe's run of iterations). For the phase's own
        recipe it is `done`; under a revision (`fallrec-train --resume --recipe-update`) that raised the cap of a
        phase that ran to its cap, or changed the rule it ended on, the phase may continue."""
        if not self.done:
            return False
        if self.budget_spent:
            return True
        cond, ran = phase.end_when, iteration - self.start_iteration
        if ran >= phase.iterations:
            return True
        if cond is None or ran < cond.min_iterations:
            return False
        if cond.unassisted_success is not None and self.held >= cond.hold_iterations:
            return True
        at_checkpoint = self.checks[-1][1] if self.checks and self.checks[-1][0] == iteration else None
        return self._check_rule_met(cond, at_checkpoint)

    def reopened(self, phases: tuple[Phase, ...], iteration: int) -> bool:
        """Whether a phase that ended goes on under these phases (a revised recipe's): see `over`."""
        return self.done and self.index < len(phases) and not self.over(phases[self.index], iteration)

    def resume_under(self, recipe: Recipe, iteration: int, samples: int, world_size: int = 1) -> None:
        """Read this progress, stored at a checkpoint at `iteration` after `samples` samples, again under the recipe
        the resume runs (a revision's): a phase the sample budget ended goes on if the budget was raised or lifted
        so that another iteration fits (it is then over by its own cap and rule only); a phase that ended on its
        cap or rule goes on if the revision raised or changed them (`over`)."""
        if self.budget_spent and (recipe.max_samples is None or samples + recipe.iteration_samples(
                self.index, world_size) <= recipe.max_samples):
            self.budget_spent = False
        if self.reopened(recipe.phases, iteration):
            self.done = False

    def window_gain(self, cond: EndCondition) -> float | None:
        """Mean of the last `check_plateau` checks minus the mean of the ones before them, over the checks from the
        phase's min_iterations on; None before there are twice that many."""
        k = cond.check_plateau
        counted = [s for it, s in self.checks if it - self.start_iteration >= cond.min_iterations]
        if k is None or len(counted) < 2 * k:
            return None
        return sum(counted[-k:]) / k - sum(counted[-2 * k:-k]) / k

    def window_mean(self, cond: EndCondition) -> float | None:
        """Mean of the last `check_plateau` checks counted by the plateau rule; None before there are that many."""
        k = cond.check_plateau
        counted = [s for it, s in self.checks if it - self.start_iteration >= cond.min_iterations]
        return None if k is None or len(counted) < k else sum(counted[-k:]) / k

    def state_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> PhaseProgress:
        known = {f.name for f in dataclasses.fields(cls)}  # a checkpoint's fields this version no longer keeps
        return cls(**{k: v for k, v in state.items() if k in known})  # (stale: the first plateau rule) drop out


def _tuples(value: Any) -> Any:
    """TOML arrays as tuples, the type of the dataclass fields they set (std_range, slope_deg, hidden sizes)."""
    return tuple(_tuples(v) for v in value) if isinstance(value, list) else value


def _phase_from_dict(data: dict[str, Any], where: str) -> Phase:
    known = {f.name for f in dataclasses.fields(Phase)}
    unknown = set(data) - known
    if unknown:
        raise RecipeError(f"{where}: unknown field(s) {sorted(unknown)}; known: {sorted(known)}")
    if "name" not in data or "iterations" not in data:
        raise RecipeError(f"{where}: a phase needs a name and an iteration cap (`iterations`)")
    data = dict(data)
    end = data.pop("end_when", None)
    if end is not None:
        end = _end_condition(end, where)
    overrides = {str(k): _tuples(v) for k, v in dict(data.pop("set", {})).items()}
    phase = Phase(**{**data, "stages": tuple(data.get("stages", ())), "set": overrides, "end_when": end})
    if not isinstance(phase.iterations, int) or phase.iterations < 1:
        raise RecipeError(f"{where}: iterations must be a positive integer, got {phase.iterations!r}")
    if phase.num_envs is not None and (not isinstance(phase.num_envs, int) or phase.num_envs < 1):
        raise RecipeError(f"{where}: num_envs must be a positive integer, got {phase.num_envs!r}")
    return phase


def describe_end(cond: EndCondition) -> str:
    """The rule in words, for the trainer's phase line."""
    after = f" (from the phase's iteration {cond.min_iterations})" if cond.min_iterations else ""
    if cond.check_success is not None:
        return f"at the first check with success >= {cond.check_success:.0%}{after}"
    if cond.check_plateau is not None:
        floor = f", at {cond.plateau_min:.0%} or more" if cond.plateau_min else ""
        return (f"once the mean of the last {cond.check_plateau} checks is not {100 * cond.min_gain:g} points above "
                f"the {cond.check_plateau} before{floor}{after}")
    return (f"once unassisted success >= {cond.unassisted_success:.0%} for {cond.hold_iterations} "
            f"iterations{after}")


def _end_condition(end: Any, where: str) -> EndCondition:
    fields = {f.name for f in dataclasses.fields(EndCondition)}
    rules = ("check_success", "check_plateau", "unassisted_success")
    if not isinstance(end, dict) or set(end) - fields or sum(end.get(k) is not None for k in rules) != 1:
        raise RecipeError(f"{where}: end_when takes one of check_success, check_plateau or unassisted_success, "
                          f"and min_iterations, min_gain and plateau_min (check_plateau) or hold_iterations "
                          f"(unassisted_success); "
                          f"got {end!r}")
    cond = EndCondition(**end)
    for name in ("check_success", "unassisted_success"):
        value = getattr(cond, name)
        if value is not None and not 0.0 < value <= 1.0:
            raise RecipeError(f"{where}: end_when needs 0 < {name} <= 1, got {value!r}")
    if cond.check_plateau is not None and (not isinstance(cond.check_plateau, int) or cond.check_plateau < 1):
        raise RecipeError(f"{where}: end_when check_plateau must be a positive integer, got {cond.check_plateau!r}")
    if cond.hold_iterations < 1 or cond.min_iterations < 0 or not 0.0 <= cond.min_gain < 1.0:
        raise RecipeError(f"{where}: end_when needs hold_iterations >= 1, min_iterations >= 0, 0 <= min_gain < 1; "
                          f"got {cond}")
    if not 0.0 <= cond.plateau_min <= 1.0 or (cond.plateau_min and cond.check_plateau is None):
        raise RecipeError(f"{where}: end_when plateau_min is a success in [0, 1] for check_plateau, got {end!r}")
    return cond


def _check_from_dict(data: Any, where: str) -> CheckCfg | None:
    if data is None:
        return None
    known = {f.name for f in dataclasses.fields(CheckCfg)}
    if not isinstance(data, dict) or set(data) - known:
        raise RecipeError(f"{where}: takes {', '.join(sorted(known))}; got {data!r}")
    cfg = CheckCfg(**{**data, "env": {str(k): _tuples(v) for k, v in dict(data.get("env", {})).items()}})
    try:
        cfg.validate(where)
    except ValueError as err:
        raise RecipeError(str(err)) from None
    return cfg


def _warm_start_from_dict(data: dict[str, Any] | None, where: str) -> WarmStart | None:
    if data is None:
        return None
    known = {f.name for f in dataclasses.fields(WarmStart)}
    if not isinstance(data, dict) or set(data) - known or not {"robots", "seconds"} <= set(data):
        raise RecipeError(f"{where}: takes robots and seconds (required), hold_s and epochs; got {data!r}")
    ws = WarmStart(**data)
    if not (isinstance(ws.robots, int) and ws.robots >= 1 and ws.seconds > 0 and ws.hold_s >= 0
            and isinstance(ws.epochs, int) and ws.epochs >= 1):
        raise RecipeError(f"{where}: needs robots >= 1, seconds > 0, hold_s >= 0, epochs >= 1; got {ws}")
    return ws


def recipe_from_dict(data: dict[str, Any], name: str) -> Recipe:
    """A recipe from its TOML (or config.json) form; every phase's settings are built once here, so a bad
    stage, preset or field is reported before any training."""
    data = dict(data)
    data.pop("name", None)
    unknown = set(data) - {"description", "preset", "set", "phases", "max_samples", "rebased", "warm_start",
                           "check"}
    if unknown:
        raise RecipeError(f"recipe {name!r}: unknown field(s) {sorted(unknown)}; known: description, preset, set, "
                          "phases, max_samples, warm_start, check")
    budget = data.get("max_samples")
    if budget is not None and (not isinstance(budget, int) or isinstance(budget, bool) or budget < 1):
        raise RecipeError(f"recipe {name!r}: max_samples must be a positive integer, got {budget!r}")
    raw_phases = data.get("phases") or []
    if not raw_phases:
        raise RecipeError(f"recipe {name!r}: no [[phases]]")
    phases = tuple(_phase_from_dict(p, f"recipe {name!r}, phase {i}") for i, p in enumerate(raw_phases))
    names = [p.name for p in phases]
    if len(set(names)) != len(names):
        raise RecipeError(f"recipe {name!r}: phase names must differ, got {names}")
    common = {str(k): _tuples(v) for k, v in dict(data.get("set", {})).items()}
    recipe = Recipe(name=name, preset=data.get("preset", "cpu"), phases=phases,
                    description=data.get("description", ""), set=common, max_samples=budget,
                    rebased=bool(data.get("rebased", False)),
                    warm_start=_warm_start_from_dict(data.get("warm_start"), f"recipe {name!r}, warm_start"),
                    check=_check_from_dict(data.get("check"), f"recipe {name!r}, check"))
    for phase in phases:
        if phase.end_when is not None and phase.end_when.needs_check and recipe.check is None:
            raise RecipeError(f"recipe {name!r}, phase {phase.name}: end_when on checks needs the recipe's "
                              "`check = { every = ..., trials = ... }`")
    first = None
    for i in range(len(phases)):
        try:
            preset = recipe.phase_preset(i)
        except ValueError as err:
            raise RecipeError(f"recipe {name!r}, phase {i} ({phases[i].name}): {err}") from err
        networks = _network_shape(preset)
        if first is not None and networks != first:
            raise RecipeError(f"recipe {name!r}, phase {i} ({phases[i].name}): the networks differ from phase 0's "
                              f"({networks} vs {first}); phases continue one set of networks")
        first = first or networks
    return recipe


def check_revision(old: Recipe, new: Recipe, progress: PhaseProgress, iteration: int, samples: int = 0) -> None:
    """Whether a run of `old` whose latest checkpoint is at `iteration` after `samples` samples, in phase
    `progress`, may continue under `new` (`fallrec-train --resume --recipe-update` or `--budget-samples`): a
    revision of the same recipe that keeps what already trained. Every phase begun so far keeps its name,
    settings and robots; their caps and end rules may change (config.json keeps the version they ran under), but
    the phase in progress may not end before `iteration`; later phases are free. The sample budget may be raised
    or lifted, not lowered. RecipeError names what differs."""
    # the phase the resume runs first: the next one, unless the revision reopens the one that ended
    resumed = dataclasses.replace(progress, checks=list(progress.checks))
    resumed.resume_under(new, iteration, samples)
    reopened = progress.done and not resumed.done
    current = progress.index + 1 if resumed.done else progress.index
    where = f"recipe {new.name!r} cannot revise the run's"
    if new.name != old.name:
        raise RecipeError(f"{where} recipe {old.name!r}: a revision keeps the recipe's name (its phases' presets "
                          "carry it)")
    for name in ("preset", "set", "rebased", "warm_start"):
        if getattr(new, name) != getattr(old, name):
            raise RecipeError(f"{where}: `{name}` changed ({getattr(old, name)!r} -> {getattr(new, name)!r}); "
                              "the run was trained under the old one")
    if new.max_samples is not None and (old.max_samples is None or new.max_samples < old.max_samples):
        raise RecipeError(f"{where}: the sample budget may be raised or lifted, not lowered ({old.max_samples} -> "
                          f"{new.max_samples})")
    if len(new.phases) <= current:
        raise RecipeError(f"{where}: it has {len(new.phases)} phases, the run is in phase {current + 1}")
    for i in range(progress.index + 1):  # begun: trained under these settings
        if new.phases[i].name != old.phases[i].name:
            raise RecipeError(f"{where}: phase {i + 1} is {old.phases[i].name!r} in the run, {new.phases[i].name!r} "
                              "in the revision")
        if (preset_identity(new.phase_preset(i)) != preset_identity(old.phase_preset(i))
                or new.phase_envs(i) != old.phase_envs(i)):
            raise RecipeError(f"{where}: phase {old.phases[i].name!r} has trained; its stages, `set` and robots "
                              "may not change (only its cap and end rule)")
    if (not progress.done or reopened) and progress.start_iteration + new.phases[current].iterations <= iteration:
        raise RecipeError(f"{where}: phase {old.phases[current].name!r} would end at iteration "
                          f"{progress.start_iteration + new.phases[current].iterations}, the run is at {iteration}")


def _network_shape(preset: Preset) -> dict[str, Any]:
    """What must stay the same across phases: the layer sizes (noise bounds and losses may change)."""
    p = preset.policy
    return {"kind": p.kind, "experts": p.num_experts, "expert_hidden": tuple(p.expert_hidden),
            "estimator_hidden": tuple(p.estimator_hidden), "gate_hidden": tuple(p.gate_hidden),
            "encoder_channels": p.encoder_channels, "latent_dim": p.latent_dim, "use_height": p.use_height,
            "use_cnn": p.use_cnn, "critic_hidden": tuple(preset.critic_hidden)}


def parse_samples(text: str) -> int:
    """'50000000', '50_000_000', '50M', '2.5e7', '500k' -> a positive number of samples."""
    scale = {"k": 10**3, "m": 10**6, "g": 10**9}.get(text[-1:].lower(), 1)
    try:
        value = float(text[:-1] if scale > 1 else text.replace("_", "")) * scale
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of samples (e.g. 50M), got {text!r}") from None
    if value < 1 or value != int(value):
        raise argparse.ArgumentTypeError(f"expected a positive whole number of samples, got {text!r}")
    return int(value)


def recipe_names() -> list[str]:
    return sorted(p.stem for p in RECIPE_DIR.glob("*.toml"))


def load_recipe(name_or_path: str) -> Recipe:
    """A recipe by name (training/rl/recipes/<name>.toml) or by path to a .toml file."""
    path = Path(name_or_path)
    if path.suffix != ".toml":
        path = RECIPE_DIR / f"{name_or_path}.toml"
        if not path.is_file():
            raise RecipeError(f"unknown recipe {name_or_path!r}; recipes: {', '.join(recipe_names())} "
                              "(or a path to a .toml file)")
    elif not path.is_file():
        raise RecipeError(f"{path}: no such recipe file")
    return recipe_from_dict(_read_toml(path), path.stem)


def _read_toml(path: Path, seen: tuple[Path, ...] = ()) -> dict[str, Any]:
    """A recipe file's fields; `extends = "NAME"` takes another recipe's (in RECIPE_DIR) and replaces the
    top-level fields this file sets (its phases, if it has [[phases]], replace all of them)."""
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as err:
        raise RecipeError(f"{path}: not valid TOML: {err}") from err
    parent = data.pop("extends", None)
    if parent is None:
        return data
    parent_path = RECIPE_DIR / f"{parent}.toml"
    if not parent_path.is_file():
        raise RecipeError(f"{path}: extends unknown recipe {parent!r}; recipes: {', '.join(recipe_names())}")
    if parent_path.resolve() in seen:
        raise RecipeError(f"{path}: extends {parent!r}, which extends it back")
    return {**_read_toml(parent_path, (*seen, path.resolve())), **data}


def describe_recipes() -> str:
    lines = []
    for name in recipe_names():
        try:
            recipe = load_recipe(name)
        except RecipeError as err:
            lines.append(f"{name}: broken ({err})")
            continue
        phases = " -> ".join(p.name for p in recipe.phases)
        default = " (default)" if name == DEFAULT_RECIPE else ""
        lines.append(f"{name}{default}: {recipe.description} [{phases}]")
    return "\n".join(lines)
