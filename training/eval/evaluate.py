"""`fallrec-eval`: Table III metrics, stress suites and the Fig. 3 expert-usage figure for checkpoints.

    fallrec-eval --checkpoint runs/x/policy.pt hold limp --trials 4000 --json eval.json --report eval.md \
                 --figure eval.html

Trials are spread evenly over the postures and run in batches on one vectorized FallRecoveryEnv
(rollout.py); metrics are defined in metrics.py and docs/evaluation.md.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from contextlib import contextmanager
from dataclasses import asdict, fields
from pathlib import Path
from typing import Any

from fallrec.training.sim.robot import SHIPPED_POLICY

from .config import EVAL_POSTURES, EvalCfg, EvalError, Range
from .report import build_report, figure_html, markdown, write_figure


def parse_range(text: str, name: str, low: float | None = None, high: float | None = None) -> Range:
    """'A' -> (A, A); 'LO:HI' -> (LO, HI), checked LO <= HI and within [low, high]."""
    parts = text.split(":")
    try:
        if len(parts) == 1:
            lo = hi = float(parts[0])
        elif len(parts) == 2:
            lo, hi = float(parts[0]), float(parts[1])
        else:
            raise ValueError
    except ValueError:
        raise EvalError(f"--{name}: expected a number or LO:HI, got {text!r}") from None
    if not lo <= hi:
        raise EvalError(f"--{name}: impossible range {text!r} (low {lo} > high {hi})")
    if (low is not None and lo < low) or (high is not None and hi > high):
        bounds = f"[{'-inf' if low is None else low}, {'inf' if high is None else high}]"
        raise EvalError(f"--{name}: {text!r} is outside {bounds}")
    return lo, hi


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="fallrec-eval", description=__doc__.split("\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--checkpoint", nargs="+", default=[str(SHIPPED_POLICY)], metavar="PATH",
                   help="policy.pt files, or 'limp' (zero torque) / 'hold' (PD hold of the default pose) / "
                        "'planner' (predictive-sampling MPC on the true state, docs/planner.md); "
                        "default: the shipped policy")
    p.add_argument("--trials", type=int, default=4000, help="trials per checkpoint, spread over postures")
    p.add_argument("--postures", default=",".join(EVAL_POSTURES), help="comma-separated initial postures")
    p.add_argument("--slope-deg", help="ground slope in degrees, A or LO:HI (random uphill direction)")
    p.add_argument("--push-mps", type=float, help="after standing, push with this horizontal velocity change")
    p.add_argument("--friction", help="ground friction LO:HI (default: the training randomization)")
    p.add_argument("--payload-kg", help="mass added to the base, LO:HI (default: the training randomization)")
    p.add_argument("--randomize", action=argparse.BooleanOptionalAction, default=True,
                   help="domain randomization of the training config (masses, gains, latency, ...)")
    p.add_argument("--episode-s", type=float, help="episode length (default 10 s, 20 s with --push-mps)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--batch-size", type=int, default=1000, help="robots simulated together")
    p.add_argument("--threads", type=int, default=2, help="physics threads")
    p.add_argument("--policy-threads", type=int, default=1,
                   help="torch threads for the policy (1 is fastest on 2 shared cores: measured 10x)")
    p.add_argument("--planner-set", action="append", default=[], metavar="FIELD=VALUE",
                   help="with --checkpoint planner: change a PlannerCfg field (repeatable), e.g. "
                        "hold_candidates=32; a tuple field takes comma-separated values")
    p.add_argument("--paired-with", type=Path, metavar="REPORT.json",
                   help="also pair every checkpoint, trial by trial, with the first checkpoint of this saved "
                        "--json report (run with the same trial settings), without running it again")
    p.add_argument("--json", type=Path, help="write every number here")
    p.add_argument("--report", type=Path, help="write the markdown report here")
    p.add_argument("--figure", type=Path, help="write the plotly HTML figure here")
    return p


def cfg_from_args(args: argparse.Namespace) -> EvalCfg:
    from fallrec.training.sim.resets import POSTURES

    if args.trials <= 0:
        raise EvalError(f"--trials must be positive, got {args.trials}")
    postures = tuple(p.strip() for p in args.postures.split(",") if p.strip())
    unknown = [p for p in postures if p not in POSTURES]
    if unknown or not postures:
        raise EvalError(f"--postures: unknown posture(s) {', '.join(unknown) or '(none given)'}; "
                        f"known: {', '.join(POSTURES)}")
    if len(set(postures)) != len(postures):
        raise EvalError(f"--postures: listed twice in {args.postures!r}")
    if args.trials < len(postures):
        raise EvalError(f"--trials {args.trials} is fewer than the {len(postures)} postures")
    if args.push_mps is not None and args.push_mps <= 0:
        raise EvalError(f"--push-mps must be positive, got {args.push_mps}")
    if args.episode_s is not None and args.episode_s <= 0:
        raise EvalError(f"--episode-s must be positive, got {args.episode_s}")
    if min(args.batch_size, args.threads, args.policy_threads) <= 0:
        raise EvalError("--batch-size, --threads and --policy-threads must be positive")
    return EvalCfg(
        trials=args.trials, postures=postures,
        slope_deg=parse_range(args.slope_deg, "slope-deg", 0.0, 45.0) if args.slope_deg else None,
        push_mps=args.push_mps,
        friction=parse_range(args.friction, "friction", 0.0) if args.friction else None,
        payload_kg=parse_range(args.payload_kg, "payload-kg") if args.payload_kg else None,
        randomize=args.randomize, episode_s=args.episode_s, seed=args.seed, batch_size=args.batch_size,
        threads=args.threads, policy_threads=args.policy_threads,
        planner=planner_overrides(args.planner_set, "planner" in args.checkpoint))


def planner_overrides(settings: list[str], planner_runs: bool) -> dict[str, Any]:
    """--planner-set FIELD=VALUE pairs as PlannerCfg field values, in each field's type; the config they make
    is validated here, before any trial runs."""
    from fallrec.training.planner import PlannerCfg

    if settings and not planner_runs:
        raise EvalError("--planner-set changes the planner: pass --checkpoint planner")
    defaults = PlannerCfg()
    names = [f.name for f in fields(PlannerCfg) if isinstance(getattr(defaults, f.name), (int, float, tuple))
             and f.name != "seed"]  # the seed is the evaluation's
    names += [f"cost.{f.name}" for f in fields(defaults.cost)]  # the cost's weights (planner/cost.py)
    out: dict[str, Any] = {}
    for item in settings:
        name, sep, text = item.partition("=")
        name = name.strip()
        if not sep or name not in names:
            raise EvalError(f"--planner-set: expected FIELD=VALUE with FIELD one of {', '.join(names)}; got {item!r}")
        owner, field_name = (defaults.cost, name.removeprefix("cost.")) if name.startswith("cost.") \
            else (defaults, name)
        current = getattr(owner, field_name)
        try:
            value: Any = tuple(float(v) for v in text.split(",")) if isinstance(current, tuple) \
                else type(current)(text)  # int("0.5") is an error, as it should be
        except ValueError:
            kind = {int: "a whole number", float: "a number"}.get(type(current), "comma-separated numbers")
            raise EvalError(f"--planner-set: {name} takes {kind}, got {text!r}") from None
        out[name] = value
    try:
        PlannerCfg.with_overrides(out).validate()  # the cost's weights too
    except ValueError as err:
        raise EvalError(f"--planner-set: {err}") from None
    return out


# Settings that do not change which trials run or how they score (a saved report with other values still pairs).
NOT_TRIAL_SETTINGS = ("threads", "policy_threads", "bootstrap", "checkpoints", "planner")


def trial_settings(config: dict) -> dict:
    """A report's `config` as JSON values, less what does not define the trials."""
    return {k: v for k, v in json.loads(json.dumps(config)).items() if k not in NOT_TRIAL_SETTINGS}


def differing_settings(a: dict, b: dict) -> list[str]:
    """The trial settings (trial_settings) in which two reports differ, sorted."""
    return sorted(k for k in a.keys() | b.keys() if a.get(k) != b.get(k))


def load_paired_reference(path: Path, cfg: EvalCfg) -> tuple[str, str]:
    """(name, per-trial outcome letters) of the first checkpoint of a saved report whose trials are this run's;
    a clear error before any trial runs otherwise."""
    try:
        saved = json.loads(path.read_text())
        config, first = saved["config"], saved["checkpoints"][0]
    except FileNotFoundError:
        raise EvalError(f"--paired-with: no file {path}") from None
    except (OSError, ValueError, KeyError, IndexError, TypeError) as err:
        raise EvalError(f"--paired-with: {path} is not a fallrec-eval --json report ({err})") from None
    if "trial_outcomes" not in first:
        raise EvalError(f"--paired-with: {path} has no per-trial outcomes (written before they were recorded); "
                        "run its checkpoint again with this run instead")
    ours = trial_settings({**asdict(cfg), "episode_s": cfg.episode_seconds})
    theirs = trial_settings(config)
    differ = differing_settings(ours, theirs)
    if differ:
        raise EvalError("--paired-with: its trials are not this run's; settings that differ: "
                        + ", ".join(f"{k} (saved {theirs.get(k)!r}, now {ours.get(k)!r})" for k in differ))
    return f"{first['name']} (saved)", first["trial_outcomes"]


def check_outputs(args: argparse.Namespace) -> None:
    """Fail before the (long) run, not after it, if an output cannot be written."""
    for flag in ("json", "report", "figure"):
        path = getattr(args, flag)
        if path is not None and not path.resolve().parent.is_dir():
            raise EvalError(f"--{flag}: folder {path.parent} does not exist")


@contextmanager
def progress_bar():
    """Yields new_task(name, total) -> advance(): one rich bar per checkpoint, on stderr."""
    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TextColumn("steps"),
               TimeElapsedColumn(), TimeRemainingColumn())
    with Progress(*columns, console=Console(stderr=True)) as progress:
        def new_task(name: str, total: int):
            task = progress.add_task(name, total=total)
            return lambda: progress.advance(task)

        yield new_task


def run(argv: list[str] | None = None) -> dict:
    args = build_parser().parse_args(argv)
    cfg = cfg_from_args(args)
    check_outputs(args)
    reference = load_paired_reference(args.paired_with, cfg) if args.paired_with else None
    from .rollout import load_controllers, run_checkpoint

    controllers = load_controllers(args.checkpoint)  # all loaded first: a bad file fails before any run
    for controller in controllers:
        if controller.kind == "planner" and cfg.planner:
            controller.name = "planner[" + ", ".join(f"{k}={v}" for k, v in cfg.planner.items()) + "]"
    import torch

    # Policy and physics alternate, so torch gets no cores to share; its extra threads only spin and slow
    # the physics threads down (a 1000-robot forward: 95 ms on 1 thread, 1.2 s on 2, on 2 busy cores).
    torch.set_num_threads(cfg.policy_threads)
    start, cpu_start = time.perf_counter(), time.process_time()
    with progress_bar() as new_task:
        results = [run_checkpoint(c, cfg, new_task) for c in controllers]
    config = {**asdict(cfg), "episode_s": cfg.episode_seconds, "checkpoints": list(args.checkpoint)}
    # CPU time next to wall time: on a shared machine the wall clock also measures the neighbours.
    timing = {"total_s": time.perf_counter() - start, "cpu_s": time.process_time() - cpu_start,
              "threads": cfg.threads}
    report = build_report(results, config, timing, cfg.seed, cfg.bootstrap, paired_reference=reference)
    if args.json:
        args.json.write_text(json.dumps(report, indent=1))
    if args.report:
        args.report.write_text(markdown(report))
    if args.figure:
        write_figure(args.figure, figure_html(report))
    print(markdown(report))
    return report


def main(argv: list[str] | None = None) -> None:
    try:
        run(argv)
    except EvalError as err:
        print(f"fallrec-eval: error: {err}", file=sys.stderr)
        raise SystemExit(2) from None
    except KeyboardInterrupt:
        print("fallrec-eval: interrupted", file=sys.stderr)
        raise SystemExit(130) from None


if __name__ == "__main__":
    main()
