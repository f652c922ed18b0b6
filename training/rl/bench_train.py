"""`fallrec-bench-train`: end-to-end training samples/s against collection alone, on the real env (issue 9).

    fallrec-bench-train                                   # cpu preset, 512 envs, threads and compile as fallrec-train
    fallrec-bench-train --compile                         # the update torch.compile'd (fallrec-train --compile)
    fallrec-bench-train --preset paper --num-envs 1024 --rounds 3
    fallrec-bench-train --set algo.l2c2_fraction=1.0      # any preset field, as in presets.apply_overrides

One `Trainer` of fallrec-train (real `FallRecoveryEnv`) first trains `--warmup` iterations through `learn()`
(compilation, caches, curricula and spread-out episode phases as in a run). Then each round times one
collection-only rollout (policy inference, env steps, storage, returns; exactly fallrec-train's "collect" phase,
then the storage is dropped) and one sequential training iteration (the same rollout + the PPO update). With
overlapped collection (`AlgoCfg.overlap_collection`, the cpu preset's default) each round also times one
overlapped iteration (preparing the late rollout and the update, with the next rollout collected beside them:
fallrec-train's steady state between checkpoints), so the sequential iteration is the baseline in the same run.
Rounds alternate the parts so that load from other processes hits all alike; means over rounds count.
Goal: end-to-end >= 0.6x (stretch 0.8x) of collection-only samples/s.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as fallrec-train: idle threads sleep (shared machine)

import argparse  # noqa: E402
import json
import statistics
import sys
import tempfile
import time
from collections.abc import Callable

import torch
from rich.console import Console

from fallrec.training.rl.presets import Preset, apply_overrides, get_preset, parse_override
from fallrec.training.rl.trainer import Trainer, default_env_factory, default_num_threads

GOAL, STRETCH = 0.6, 0.8


def measure(
    preset: Preset,
    num_envs: int | None = None,
    rounds: int = 5,
    warmup: int = 2,
    seed: int = 0,
    env_factory: Callable = default_env_factory,
    on_round: Callable[[int, tuple, tuple], None] | None = None,
) -> dict:
    """Collection-only and end-to-end timings of `preset` on `num_envs` envs (default: the preset's).

    Returns samples_per_iteration, collect_only_s (mean rollout time without update), e2e_collect_s and
    e2e_learn_s (mean rollout and update time of a sequential training iteration), e2e_iteration_s (their sum),
    the samples/s of both, sequential_ratio = e2e / collect-only samples/s, learn_fraction = learn / iteration
    time, and the per-round times. The same from process CPU time (`*_cpu_s`, `cpu_ratio`): on a loaded machine
    a steadier measure of the work itself. With overlapped collection also overlap_iteration_s (wall time of an
    overlapped iteration), overlap_collect_s / overlap_learn_s (its rollout and update, side by side),
    overlap_samples_per_s, overlap_ratio and overlap_cpu_s. `ratio` is the preset's own: overlapped if it
    overlaps. `on_round(i, wall_times, cpu_times)` is called per round (collect-only, collect, learn[, overlapped]).
    """
    if rounds < 1 or warmup < 1:
        raise ValueError("rounds and warmup must be at least 1")
    num_envs = num_envs or preset.num_envs
    preset.save_interval = 10**9  # warm-up writes only its final checkpoint
    per_round: list[tuple[float, float, float]] = []
    per_round_cpu: list[tuple[float, float, float]] = []
    with tempfile.TemporaryDirectory(prefix="fallrec-bench-train-") as tmp:
        trainer = Trainer(preset, tmp, num_envs, seed, env_factory=env_factory, console=Console(quiet=True),
                          export_on_finish=False)
        try:
            start = time.perf_counter()
            trainer.learn(warmup, progress=False)
            warmup_s = time.perf_counter() - start
            obs = trainer.env.get_observations().to(trainer.device)
            overlapped = trainer.worker is not None
            beside: list[tuple[float, float]] = []  # overlapped iterations: (rollout, update) seconds
            for i in range(rounds):
                clock = _Clock()
                obs = trainer._rollout(obs)
                clock.lap()  # collection only
                trainer.alg.storage.clear()  # no update: the next rollout refills it
                obs = trainer._collect(obs)
                clock.lap()  # sequential training iteration: collection
                trainer.alg.update()
                clock.lap()  # sequential training iteration: learning
                if overlapped:  # not counted: a rollout, and an update with the next one collected beside it
                    obs = trainer._collect(obs)
                    obs, _, _ = trainer.train_iteration(obs, rollout_ready=True, prefetch=True)
                    clock.lap()
                    # the steady state: prepare that late rollout and update, the next rollout beside both
                    obs, _, times = trainer.train_iteration(obs, rollout_ready=True, prefetch=True)
                    clock.lap()
                    beside.append((times.collect_s, times.learn_s))
                    obs, _, _ = trainer.train_iteration(obs, rollout_ready=True, prefetch=False)  # consume it
                    del clock.wall[3], clock.cpu[3]
                per_round.append(tuple(clock.wall))
                per_round_cpu.append(tuple(clock.cpu))
                if on_round is not None:
                    on_round(i + 1, per_round[-1], per_round_cpu[-1])
        finally:
            trainer.close()
    samples = num_envs * preset.algo.num_steps_per_env
    collect_only_s = statistics.fmean(r[0] for r in per_round)
    e2e_collect_s = statistics.fmean(r[1] for r in per_round)
    e2e_learn_s = statistics.fmean(r[2] for r in per_round)
    e2e_iteration_s = e2e_collect_s + e2e_learn_s
    collect_sps, e2e_sps = samples / collect_only_s, samples / e2e_iteration_s
    cpu = [statistics.fmean(r[k] for r in per_round_cpu) for k in range(3)]
    overlap: dict = {}
    if overlapped:
        overlap_s = statistics.fmean(r[3] for r in per_round)
        overlap = {
            "overlap_iteration_s": overlap_s,
            "overlap_collect_s": statistics.fmean(b[0] for b in beside),
            "overlap_learn_s": statistics.fmean(b[1] for b in beside),
            "overlap_samples_per_s": samples / overlap_s,
            "overlap_ratio": collect_only_s / overlap_s,
            "overlap_cpu_s": statistics.fmean(r[3] for r in per_round_cpu),
        }
    return {
        "preset": preset.name,
        "num_envs": num_envs,
        "steps_per_env": preset.algo.num_steps_per_env,
        "samples_per_iteration": samples,
        "threads": torch.get_num_threads(),
        "torch_compile": preset.algo.torch_compile,
        "l2c2_fraction": preset.algo.l2c2_fraction,
        "overlap_collection": overlapped,
        "warmup_iterations": warmup,
        "warmup_s": warmup_s,
        "rounds": rounds,
        "collect_only_s": collect_only_s,
        "e2e_collect_s": e2e_collect_s,
        "e2e_learn_s": e2e_learn_s,
        "e2e_iteration_s": e2e_iteration_s,
        "collect_only_samples_per_s": collect_sps,
        "e2e_samples_per_s": e2e_sps,
        "ratio": overlap["overlap_ratio"] if overlap else e2e_sps / collect_sps,
        "sequential_ratio": e2e_sps / collect_sps,
        "learn_fraction": e2e_learn_s / e2e_iteration_s,
        "collect_only_cpu_s": cpu[0],
        "e2e_collect_cpu_s": cpu[1],
        "e2e_learn_cpu_s": cpu[2],
        "cpu_ratio": cpu[0] / (cpu[1] + cpu[2]),
        **overlap,
        "per_round": per_round,
        "per_round_cpu": per_round_cpu,
    }


class _Clock:
    """Wall and process CPU time of consecutive laps."""

    def __init__(self) -> None:
        self.wall: list[float] = []
        self.cpu: list[float] = []
        self._wall, self._cpu = time.perf_counter(), time.process_time()

    def lap(self) -> None:
        wall, cpu = time.perf_counter(), time.process_time()
        self.wall.append(wall - self._wall)
        self.cpu.append(cpu - self._cpu)
        self._wall, self._cpu = wall, cpu


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="fallrec-bench-train", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="cpu", help="training preset (fallrec-train --help lists them), default cpu")
    p.add_argument("--num-envs", type=int, default=None, help="envs (default: the preset's, 512 for cpu)")
    p.add_argument("--rounds", type=int, default=5, help="timed rounds, each one collect-only + one training iteration")
    p.add_argument("--warmup", type=int, default=2, help="training iterations before timing")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: fallrec-train's)")
    p.add_argument("--compile", action=argparse.BooleanOptionalAction, default=False,
                   help="AlgoCfg.torch_compile, default off as in fallrec-train (--compile: the compiled update)")
    p.add_argument("--set", dest="overrides", type=parse_override, action="append", default=[],
                   metavar="FIELD=VALUE", help="override a preset field, e.g. algo.l2c2_fraction=1.0 (repeatable)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="also print the result dict as JSON (last)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        preset = get_preset(args.preset)
        apply_overrides(preset, dict(args.overrides))
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    preset.algo.torch_compile = args.compile
    if (args.num_envs is not None and args.num_envs < 1) or args.rounds < 1 or args.warmup < 1:
        print("error: --num-envs, --rounds and --warmup must be positive", file=sys.stderr)
        return 2
    torch.set_num_threads(args.threads or default_num_threads())
    torch.set_flush_denormal(True)  # as fallrec-train
    n = args.num_envs or preset.num_envs
    a = preset.algo
    print(f"fallrec-bench-train: preset {preset.name}, {n} envs x {a.num_steps_per_env} steps = "
          f"{n * a.num_steps_per_env} samples per iteration, {torch.get_num_threads()} torch threads, "
          f"compile {'on' if a.torch_compile else 'off'}, l2c2_fraction {a.l2c2_fraction:g}, "
          f"overlapped collection {'on' if a.overlap_collection else 'off'}, "
          f"{os.cpu_count()} cores; warm-up {args.warmup} iterations", flush=True)
    extra = " | overlapped iteration s" if a.overlap_collection else ""
    print(f"round | collect-only s | e2e collect s | e2e learn s{extra} | CPU s: collect-only, e2e collect, e2e learn"
          f"{', overlapped' if extra else ''}", flush=True)

    def on_round(i: int, wall: tuple, cpu: tuple) -> None:
        overlapped = f" | {wall[3]:22.3f}" if len(wall) > 3 else ""
        print(f"{i:5d} | {wall[0]:14.3f} | {wall[1]:13.3f} | {wall[2]:11.3f}{overlapped} | "
              + ", ".join(f"{c:.3f}" for c in cpu), flush=True)

    r = measure(preset, n, args.rounds, args.warmup, args.seed, on_round=on_round)
    verdict = "goal met" if r["ratio"] >= GOAL else "goal not met"
    print(f"warm-up            : {r['warmup_s']:.1f} s for {r['warmup_iterations']} iterations")
    print(f"collection only    : {r['collect_only_samples_per_s']:9.0f} samples/s "
          f"({r['collect_only_s']:.3f} s per rollout)")
    sequential = "sequential         " if r["overlap_collection"] else "end to end         "
    print(f"{sequential}: {r['e2e_samples_per_s']:9.0f} samples/s "
          f"(collect {r['e2e_collect_s']:.3f} s + learn {r['e2e_learn_s']:.3f} s per iteration), "
          f"ratio {r['sequential_ratio']:.3f}")
    print(f"learn / collect    : {r['e2e_learn_s'] / r['e2e_collect_s']:9.3f}   "
          f"(learning is {100 * r['learn_fraction']:.0f} % of a sequential iteration)")
    print(f"CPU-time ratio     : {r['cpu_ratio']:9.3f}   (process CPU s: collect-only {r['collect_only_cpu_s']:.3f}, "
          f"e2e collect {r['e2e_collect_cpu_s']:.3f} + learn {r['e2e_learn_cpu_s']:.3f}; steadier under load)")
    if r["overlap_collection"]:
        print(f"overlapped         : {r['overlap_samples_per_s']:9.0f} samples/s ({r['overlap_iteration_s']:.3f} s per "
              f"iteration: update {r['overlap_learn_s']:.3f} s beside the next rollout {r['overlap_collect_s']:.3f} s; "
              f"{r['overlap_samples_per_s'] / r['e2e_samples_per_s']:.2f}x sequential; CPU {r['overlap_cpu_s']:.3f} s)")
    print(f"ratio e2e/collect  : {r['ratio']:9.3f}   (goal >= {GOAL}, stretch {STRETCH}: {verdict})"
          f"{' (overlapped)' if r['overlap_collection'] else ''}")
    if args.json:
        print(json.dumps(r, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
