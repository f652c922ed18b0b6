"""`fallrec-train`: the command line of the trainer (trainer.py). By default it runs the default recipe
(recipe.py, recipes/*.toml) from scratch; --preset trains one preset, --init-from continues a checkpoint under a
stage, --export and --average write files from checkpoints.

    fallrec-train --out runs/r                                   # the default recipe (bc), every phase, unattended
    fallrec-train --out runs/r --resume                          # after a crash or kill -9: inside its phase
    fallrec-train --preset cpu --iterations 1500 --out runs/cpu0  # one preset
    fallrec-train --recipe bc --init-from runs/bc/bc.pt --out runs/r   # from a warm start of your own (rl/bc.py)
    torchrun --nproc_per_node=2 -m fallrec.training.rl.train --preset cpu --out runs/ddp   # gloo on CPU
"""

from __future__ import annotations

import os

# Idle OpenMP threads sleep instead of spinning. On this shared 2-core machine any other busy process turns
# spin-waiting into a ~10x slower update (measured: 33-52 s -> 3.6-4 s per update under load). Must be set
# before torch loads libgomp; an explicit OMP_WAIT_POLICY in the environment wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse  # noqa: E402
import dataclasses
import json
import sys
from collections.abc import Callable
from pathlib import Path

import torch
import torch.distributed as dist
from rich.console import Console

from fallrec.training.rl.check import CheckCfg
from fallrec.training.rl.export import export_checkpoint
from fallrec.training.rl.policy_io import TRAIN_FORMAT, CheckpointError, read_checkpoint
from fallrec.training.rl.presets import (
    Preset,
    apply_overrides,
    describe_presets,
    get_preset,
    parse_override,
    saved_preset,
    staged_preset,
)
from fallrec.training.rl.recipe import (
    DEFAULT_RECIPE,
    PhaseProgress,
    Recipe,
    check_revision,
    describe_recipes,
    load_recipe,
    parse_samples,
    recipe_from_dict,
)
from fallrec.training.rl.trainer import (
    Distributed,
    Trainer,
    check_recipe_start,
    default_num_threads,
    run_recipe,
)

NO_BUDGET = "none"


def parse_budget(text: str) -> int | str:
    """--budget-samples: a number of samples (recipe.parse_samples), or 'none' for no budget."""
    return NO_BUDGET if text.strip().lower() == NO_BUDGET else parse_samples(text)


def _budget(args: argparse.Namespace) -> int | None:
    """The sample budget --budget-samples asks for (None: none); only when the flag was given."""
    return None if args.budget_samples == NO_BUDGET else args.budget_samples


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="fallrec-train",
        description="Train the MoE fall-recovery policy (PPO, rsl-rl-lib) headless.",
        epilog="recipes (--recipe NAME, or a .toml path; the default runs when no --preset is given):\n"
               + describe_recipes() + "\n\npresets:\n" + describe_presets(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--recipe", default=None,
                        help=f"run a recipe's phases unattended (listed below; default {DEFAULT_RECIPE!r} when no "
                             "--preset or --init-from is given); --resume continues it inside its phase")
    parser.add_argument("--preset", default=None,
                        help="train one preset (listed below) instead of a recipe; with --recipe: the base preset "
                             "the recipe's phases build on, instead of the recipe's own (recorded in config.json)")
    parser.add_argument("--iterations", type=int, default=None,
                        help="the run's last PPO iteration (a run from a checkpoint counts on from its iteration)")
    parser.add_argument("--num-envs", type=int, default=None, help="envs per process (default: the preset's)")
    parser.add_argument("--seed", type=int, default=None, help="seed, default 0; rank r uses seed + r")
    parser.add_argument("--out", required=True,
                        help="run directory, e.g. runs/NAME (with --export: the folder for policy.pt; with "
                             "--average: the .pt file to write)")
    parser.add_argument("--resume", action="store_true", help="continue the run in --out from checkpoints/latest.pt")
    parser.add_argument("--init-from", metavar="CHECKPOINT", default=None,
                        help="start a new run in --out from another run's training checkpoint (model_<it>.pt or "
                             "latest.pt): its networks, optimizer, normalizers, curricula, counters and random "
                             "state, under its preset (or --preset, same networks) plus --stage; or from a warm "
                             "start (python -m fallrec.training.rl.bc fit), also with --recipe")
    parser.add_argument("--export", metavar="CHECKPOINT", default=None,
                        help="write policy.pt and policy.onnx of a training checkpoint into --out, then exit")
    parser.add_argument("--average", metavar="CHECKPOINT", nargs="+", default=None,
                        help="write the parameter mean of these training checkpoints of one run (weight "
                             "averaging) to --out FILE.pt, then exit")
    parser.add_argument("--stage", default=None,
                        help="with --init-from: the settings to continue under (listed below), e.g. polish; "
                             "several comma-separated apply in order, as a recipe phase's stages "
                             "(polish,stuck-replay,quiet)")
    parser.add_argument("--device", default="cpu", choices=["cpu", "cuda"], help="learner device (env stays on CPU)")
    parser.add_argument("--save-interval", type=int, default=None, help="checkpoint every K iterations")
    parser.add_argument("--threads", type=int, default=None,
                        help="torch threads per process (default: the cores divided by the processes)")
    parser.add_argument("--set", dest="overrides", type=parse_override, action="append", default=[],
                        metavar="FIELD=VALUE", help="a new run: override a preset field after --preset/--stage, e.g. "
                        "algo.l2c2_fraction=0.25 (repeatable; recorded in config.json, so a resume keeps it)")
    parser.add_argument("--overlap", action=argparse.BooleanOptionalAction, default=None,
                        help="collect the next rollout while the update runs (AlgoCfg.overlap_collection; default: "
                             "the preset's, on for cpu); part of a run's settings, so a resumed run keeps its own")
    parser.add_argument("--recipe-update", action="store_true",
                        help="with --resume of a recipe run: continue under the recipe file's current version "
                             "(--recipe, default the run's): caps, end rules, the check and phases not yet begun may "
                             "change, what already ran may not; recorded in config.json (recipe_revisions)")
    parser.add_argument("--budget-samples", type=parse_budget, default=None, metavar="N|none",
                        help="a recipe run's sample budget (e.g. 16M): it ends before an iteration that would pass "
                             "it, in whichever phase. With --resume it raises or lifts (none) the budget of a run "
                             "that has one, e.g. a Table III row continued as a run of its own; recorded in "
                             "config.json (recipe_revisions)")
    parser.add_argument("--check-every", type=int, default=None, metavar="K",
                        help="a preset or stage run: every K iterations run the mean policy on --check-trials fixed "
                             "unassisted trials (rl/check.py; TensorBoard Check/success); a recipe sets its own "
                             "`check`")
    parser.add_argument("--check-trials", type=int, default=None, metavar="N",
                        help=f"trials per check (default {CheckCfg.trials}); a resumed run keeps its check unless "
                             "these flags change it")
    parser.add_argument("--check-set", dest="check_env", type=parse_override, action="append", default=[],
                        metavar="FIELD=VALUE", help="an EnvCfg field of the check's trial env (repeatable), e.g. "
                        "terrain.slope_fraction=1.0 terrain.slope_deg='(15.0, 15.0)' for a check on 15 deg slopes")
    parser.add_argument("--compile", action=argparse.BooleanOptionalAction, default=False,
                        help="torch.compile the update's actor and critic (AlgoCfg.torch_compile), default off: on 2 "
                             "CPU cores it made 6-expert updates ~6%% faster, 4-expert ones slower end to end and "
                             "8-expert ones 5x slower (docs/training.md); the first run compiles ~40 s; eager if it "
                             "fails")
    return parser


def resolve_run_args(args: argparse.Namespace) -> tuple[Preset, int, int]:
    """Preset, envs per process and seed. A resumed run takes them from its config.json; explicit flags that
    disagree with it are an error (CheckpointError naming the field). A run started --init-from takes them from
    the parent checkpoint unless given, and applies --stage."""
    config_path = Path(args.out) / "config.json"
    if args.stage is not None and args.init_from is None:
        raise ValueError("--stage continues a trained run: pass --init-from CHECKPOINT")
    if args.init_from is not None:
        if args.resume:
            raise ValueError("--init-from starts a new run; to continue it later pass only --resume")
        parent = read_checkpoint(args.init_from, TRAIN_FORMAT).get("run", {})
        recorded = saved_preset(parent, args.init_from)
        preset = get_preset(args.preset) if args.preset else recorded
        for stage in args.stage.split(",") if args.stage is not None else ():
            preset = staged_preset(preset, stage.strip())
        num_envs = args.num_envs or parent.get("num_envs")
        seed = args.seed if args.seed is not None else parent.get("seed", 0)
    elif not args.resume:
        preset, num_envs, seed = get_preset(args.preset or "cpu"), args.num_envs, args.seed or 0
    if args.init_from is not None or not args.resume:  # a new run: --set and --overlap set it
        apply_overrides(preset, dict(args.overrides))
        if args.overlap is not None:
            preset.algo.overlap_collection = args.overlap
        return preset, num_envs, seed
    if args.overrides:
        raise ValueError("--set changes a run's settings: it applies to new runs only, not to --resume")
    if not config_path.is_file():
        raise CheckpointError(f"{args.out}: nothing to resume (no config.json)")
    config = json.loads(config_path.read_text())
    saved = config["run"]
    preset = saved_preset(saved, config_path)
    preset.save_interval = config.get("save_interval", preset.save_interval)
    for flag, given, stored in (("--preset", args.preset, preset.name), ("--num-envs", args.num_envs,
                                saved["num_envs"]), ("--seed", args.seed, saved["seed"]),
                                ("--overlap", args.overlap, preset.algo.overlap_collection)):
        if given is not None and given != stored:
            raise CheckpointError(f"{config_path}: {flag} {given} does not match the run's {stored}")
    return preset, saved["num_envs"], saved["seed"]


def _recipe_run(args: argparse.Namespace) -> Recipe | None:
    """The recipe a command runs, or None for a preset / stage run. A resumed recipe run takes its recipe from
    config.json (the one it started with); --recipe then must name the same one."""
    config_path = Path(args.out) / "config.json"
    if args.resume and config_path.is_file():
        saved = json.loads(config_path.read_text()).get("recipe")
        if saved is None:
            if args.recipe or args.budget_samples is not None:
                flag = "--recipe" if args.recipe else "--budget-samples"
                raise ValueError(f"{args.out} is a --preset run, not a recipe run: resume it without {flag}")
            return None
        if args.recipe and Path(args.recipe).stem != saved["name"]:
            raise ValueError(f"{args.out} runs recipe {saved['name']!r}, not {args.recipe!r}")
        recipe = recipe_from_dict(saved, saved["name"])
        if args.recipe_update or args.budget_samples is not None:
            recipe = _revised_recipe(args, recipe)
        if args.preset is not None and args.preset != recipe.preset:
            raise ValueError(f"{args.out} runs recipe {recipe.name!r} on preset {recipe.preset!r}, not "
                             f"{args.preset!r}")
    elif args.recipe_update:
        raise ValueError("--recipe-update revises the recipe of a run being resumed: pass it with --resume and the "
                         "--out of a recipe run")
    elif args.recipe or (args.preset is None and args.init_from is None and not args.resume):
        recipe = load_recipe(args.recipe or DEFAULT_RECIPE)
        if args.recipe and args.preset is not None:  # the recipe's phases on another base preset
            recipe = recipe.with_base(preset=args.preset)
        if args.budget_samples is not None:
            recipe = recipe.with_budget(_budget(args))
    elif args.budget_samples is not None:
        raise ValueError("--budget-samples is a recipe run's sample budget: pass it with --recipe, or with --resume "
                         "of a recipe run")
    else:
        return None
    check_recipe_start(args.init_from, args.resume)  # here too: a bad start is one line, before torch starts
    given = [flag for flag, value in (("--stage", args.stage), ("--iterations", args.iterations),
                                      ("--num-envs", args.num_envs), ("--overlap", args.overlap),
                                      ("--set", args.overrides), ("--check-every", args.check_every),
                                      ("--check-trials", args.check_trials), ("--check-set", args.check_env))
             if value]
    if given:
        raise ValueError(f"{', '.join(given)}: a recipe sets every phase's settings and length (recipe "
                         f"{recipe.name!r}); edit or copy its .toml, or train a --preset instead")
    return recipe


def _revised_recipe(args: argparse.Namespace, saved: Recipe) -> Recipe:
    """The recipe a resumed run goes on under: the file's current version (--recipe-update) and/or the run's own
    with another sample budget (--budget-samples), checked against what the run already trained
    (recipe.check_revision)."""
    latest = Path(args.out) / "checkpoints" / "latest.pt"
    if not latest.is_file():
        raise ValueError(f"{args.out}: no checkpoint yet; a run that has not trained starts anew (without --resume) "
                         "under the current file and budget")
    data = read_checkpoint(latest, TRAIN_FORMAT)
    new = saved
    if args.recipe_update:
        new = load_recipe(args.recipe or saved.name)
        if saved.rebased or saved.max_samples is not None:  # a run on another base or budget (table3.py's rows)
            new = new.with_base(preset=saved.preset if saved.rebased else None, max_samples=saved.max_samples)
    if args.budget_samples is not None:
        new = new.with_budget(_budget(args))
    check_revision(saved, new, PhaseProgress.from_state(data["recipe_phase"]), data["iteration"],
                   data["total_samples"])
    return new


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    console = Console()
    if args.export is not None and args.average is not None:
        console.print("[red]error:[/red] --export and --average are separate commands: pass one")
        return 2
    if args.export is not None or args.average is not None:  # one-file commands: write, report, exit
        from fallrec.training.rl.average import write_average

        try:
            if args.export is not None:
                path = export_checkpoint(args.export, args.out)
                done = f"exported {args.export} -> {path}, {path.with_suffix('.onnx')}"
            else:
                path = write_average(args.average, args.out)
                done = f"averaged {len(args.average)} checkpoints -> {path}"
        except (CheckpointError, ValueError) as err:
            console.print(f"[red]error:[/red] {err}")
            return 2
        console.print(done)
        return 0
    distributed = Distributed.from_env()
    try:
        recipe = _recipe_run(args)
        if recipe is None:
            preset, num_envs, seed = resolve_run_args(args)
        elif args.resume and (Path(args.out) / "config.json").is_file():
            seed = json.loads((Path(args.out) / "config.json").read_text())["run"]["seed"]
            if args.seed is not None and args.seed != seed:
                raise CheckpointError(f"{args.out}: --seed {args.seed} does not match the run's {seed}")
        else:
            seed = args.seed or 0
    except (ValueError, CheckpointError) as err:
        console.print(f"[red]error:[/red] {err}")
        return 2
    if recipe is not None:
        def start(device: str) -> None:
            run_recipe(recipe, args.out, seed, device, args.resume, distributed=distributed, console=console,
                       torch_compile=args.compile, save_interval=args.save_interval, warm_start=args.init_from)

        return _train(args, distributed, console, start)
    if args.save_interval is not None:
        preset.save_interval = args.save_interval
    num_envs = num_envs or preset.num_envs
    iterations = args.iterations if args.iterations is not None else preset.iterations
    try:
        _check_iterations(args, iterations)
    except (ValueError, CheckpointError) as err:
        console.print(f"[red]error:[/red] {err}")
        return 2
    preset.algo.torch_compile = args.compile
    try:
        check = preset_check(args)
    except ValueError as err:
        console.print(f"[red]error:[/red] {err}")
        return 2

    def start(device: str) -> None:
        trainer = Trainer(preset, args.out, num_envs, seed, device, args.resume, distributed=distributed,
                          console=console, init_from=args.init_from, check=check)
        if distributed.is_main:
            console.print(f"[bold]fallrec-train[/bold] preset {preset.name}, {num_envs} envs x "
                          f"{distributed.world_size} proc, iteration {trainer.iteration} -> {iterations}, "
                          f"out {args.out}")
        trainer.learn(iterations)
        trainer.close()

    return _train(args, distributed, console, start)


def preset_check(args: argparse.Namespace) -> CheckCfg | None:
    """The check of a preset or stage run: --check-every/--check-trials, on top of the check a resumed run was
    started with (config.json `check`; a check only observes, so a resume may change it)."""
    saved = None
    config_path = Path(args.out) / "config.json"
    if args.resume and config_path.is_file():
        saved = json.loads(config_path.read_text()).get("check")
    if saved is None and args.check_every is None:
        if args.check_trials is not None or args.check_env:
            raise ValueError("--check-trials and --check-set shape the check that --check-every turns on: pass "
                             "--check-every K too")
        return None
    check = CheckCfg(**saved) if saved is not None else CheckCfg(every=args.check_every)
    changes = {key: value for key, value in (("every", args.check_every), ("trials", args.check_trials))
               if value is not None}
    if args.check_env:
        changes["env"] = {**check.env, **dict(args.check_env)}
    check = dataclasses.replace(check, **changes)
    check.validate("--check-every/--check-trials")
    return check


def _check_iterations(args: argparse.Namespace, iterations: int) -> None:
    """--iterations is the run's last iteration, and a run from a checkpoint counts on from its iteration: a
    stage run `--init-from model_10000.pt --iterations 300` would train nothing and export the parent unchanged."""
    if args.init_from is not None and not args.resume:
        start = read_checkpoint(args.init_from, TRAIN_FORMAT)["iteration"]
        if iterations <= start:
            raise ValueError(f"--iterations {iterations} is not beyond {args.init_from}'s iteration {start}: "
                             f"iterations count on from the parent's, so {start} + N trains N more "
                             f"(e.g. --iterations {start + iterations})")
    elif args.resume and (Path(args.out) / "checkpoints" / "latest.pt").is_file():
        start = read_checkpoint(Path(args.out) / "checkpoints" / "latest.pt", TRAIN_FORMAT)["iteration"]
        if iterations < start:
            raise ValueError(f"--iterations {iterations} is below {args.out}'s iteration {start} (the run's last "
                             f"iteration, not a count of more)")


def _train(args: argparse.Namespace, distributed: Distributed, console: Console, start: Callable[[str], None]
           ) -> int:
    """Set up torch (threads, denormals, device, process group), then `start(device)` (one preset run or a
    recipe); a user error is one line and an exit code (2: bad setting, 1: the run directory refused)."""
    device = args.device
    if device == "cuda":
        if not torch.cuda.is_available():
            console.print("[red]error:[/red] --device cuda but no CUDA device is available")
            return 2
        device = f"cuda:{distributed.local_rank}"
        torch.cuda.set_device(device)
    torch.set_num_threads(args.threads or default_num_threads(distributed.world_size))
    torch.set_flush_denormal(True)  # denormal Adam moments / activations are ~100x slower on x86
    distributed.init(device)
    try:
        start(device)
    except (CheckpointError, FileExistsError) as err:
        console.print(f"[red]error:[/red] {err}")
        return 1
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()
    if distributed.is_main:
        console.print(f"done: {args.out}/policy.pt, {args.out}/policy.onnx")
    return 0


if __name__ == "__main__":
    sys.exit(main())
