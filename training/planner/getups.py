"""Record the planner's get-ups for the reverse curriculum: `fallrec-record-getups --out assets/getups/biped10.npz`.

    robots reset to the four fallen postures (the training pose bank, flat ground, nominal physics) -> the
    predictive sampler drives each one until it has stood without a break for `hold_s` -> its states every
    `frame_stride` control steps, from the fallen start to the end of that hold, go into a GetupBank
    (sim/resets.py).

Why the hold: the planner's first stand is a lunge (base up to 0.43 m, median base speed ~5 at that moment), and
from states just before it a PD hold of the default pose was still standing 3 s later in only 16 % of 64 starts.
A reverse curriculum needs its first starts to be easy, so each recording ends in a quiet stand.

The env's `getup` starts (GetupStartCfg) then begin episodes along these trajectories, late ones first. The
planner reads the true state, the policy never does: the recording only supplies start states, so what is
learned stays a proprioceptive policy on the paper's rewards.
"""

from __future__ import annotations

import argparse
import functools
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from fallrec.training.sim.resets import FALLEN_POSTURES, GetupBank

from .bench import make_env
from .sampling import PlannerCfg, PredictiveSampler


def record_getups(num: int, seconds: float = 8.0, seed: int = 0, cfg: PlannerCfg | None = None,
                  frame_stride: int = 2, hold_s: float = 1.0, nthread: int = 2,
                  log: Callable[[str], None] | None = None) -> tuple[GetupBank, dict]:
    """Planner get-ups from `num` fallen starts (postures in turn); robots that have not stood for `hold_s`
    without a break within `seconds`, or whose physics went unstable, are left out. Returns the bank and a
    summary."""
    if num < 1 or seconds <= 0 or frame_stride < 1 or hold_s < 0:
        raise ValueError(f"need num >= 1, seconds > 0, frame_stride >= 1, hold_s >= 0; got {num}, {seconds}, "
                         f"{frame_stride}, {hold_s}")
    env = make_env(num, False, seed, nthread)
    ids = np.arange(num)
    postures = np.array(FALLEN_POSTURES)[ids % len(FALLEN_POSTURES)]
    for p in FALLEN_POSTURES:
        env.reset_envs(ids[postures == p], posture=p)
    planner = PredictiveSampler(env, cfg or PlannerCfg(seed=seed))
    steps = int(round(seconds / env.step_dt))
    qpos, qvel = [env.qpos.copy()], [env.qvel.copy()]
    log = log or functools.partial(print, flush=True)
    hold_steps = max(1, int(round(hold_s / env.step_dt)))
    first = np.full(num, -1)           # control step of the first stand
    done = np.full(num, -1)            # control step at the end of the unbroken hold
    run = np.zeros(num, np.int64)      # control steps standing without a break
    broken = np.zeros(num, dtype=bool)  # reset by the env (unstable physics): the trajectory is cut
    t0 = time.perf_counter()
    try:
        for t in range(steps):
            active = ids[(done < 0) & ~broken]
            if not len(active):
                break
            actions = np.zeros((num, env.num_actions))  # robots done hold the default pose
            actions[active] = planner.act(active)
            env.step(torch.from_numpy(actions).float())
            broken |= env.episode_length_buf.numpy() != t + 1
            if (t + 1) % frame_stride == 0:
                qpos.append(env.qpos.copy())
                qvel.append(env.qvel.copy())
            standing = env.standing() & ~broken
            first[(first < 0) & standing] = t + 1
            run = np.where(standing, run + 1, 0)
            done[(done < 0) & (run >= hold_steps)] = t + 1
            if (t + 1) % 50 == 0:
                log(f"  {(t + 1) * env.step_dt:4.1f} s: {int((first >= 0).sum())}/{num} stood, "
                    f"{int((done >= 0).sum())} held {hold_s:g} s")
    finally:
        planner.close()
        env.close()
    wall = time.perf_counter() - t0
    qpos_f, qvel_f = np.stack(qpos), np.stack(qvel)  # (frames, num, ·)
    kept = np.flatnonzero((done >= 0) & ~broken)
    if not len(kept):
        raise RuntimeError(f"no robot of {num} stood for {hold_s} s within {seconds} s: nothing to record")
    stand = done[kept] // frame_stride  # last recorded frame of the hold
    stand = np.minimum(stand, len(qpos_f) - 1)
    start = np.concatenate([[0], np.cumsum(stand + 1)[:-1]]).astype(np.int64)
    bank = GetupBank(
        np.concatenate([qpos_f[:s + 1, i] for i, s in zip(kept, stand, strict=True)]),
        np.concatenate([qvel_f[:s + 1, i] for i, s in zip(kept, stand, strict=True)]),
        start, stand, frame_stride * env.step_dt, postures[kept])
    summary = {
        "starts": num, "stood": len(kept), "unstable": int(broken.sum()),
        "per_posture": {p: f"{int(np.isin(kept, ids[postures == p]).sum())}/{int((postures == p).sum())}"
                        for p in FALLEN_POSTURES},
        "median_first_stand_s": float(np.median(first[kept]) * env.step_dt),
        "median_end_s": float(np.median(done[kept]) * env.step_dt),
        "frames": int(len(bank.qpos)), "wall_s": wall, "robot": env.robot.name,
    }
    return bank, summary


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="fallrec-record-getups", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, required=True, help=".npz to write (GetupStartCfg.path; the default is "
                                                            "assets/getups/<robot>.npz)")
    p.add_argument("--num", type=int, default=128, help="fallen starts, the four postures in turn")
    p.add_argument("--seconds", type=float, default=8.0, help="give up on a robot not done after this")
    p.add_argument("--hold", type=float, default=1.0, help="s of unbroken standing that end a get-up")
    p.add_argument("--frame-stride", type=int, default=2, help="record every k-th control step (50 Hz / k)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args(argv)
    try:
        bank, summary = record_getups(args.num, args.seconds, args.seed, frame_stride=args.frame_stride,
                                      hold_s=args.hold, nthread=args.threads)
    except (RuntimeError, ValueError) as e:
        raise SystemExit(f"fallrec-record-getups: {e}") from None
    bank.save(args.out, summary["robot"])
    print(f"{summary['stood']}/{summary['starts']} stood ({summary['per_posture']}), {summary['unstable']} unstable, "
          f"median first stand {summary['median_first_stand_s']:.2f} s, held by {summary['median_end_s']:.2f} s; "
          f"{summary['frames']} frames in "
          f"{summary['wall_s']:.0f} s -> {args.out}")


if __name__ == "__main__":
    main()
