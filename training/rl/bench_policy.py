"""Micro-benchmark of the MoE head: batched experts (one bmm per layer) vs a python loop, fp32 vs bf16 autocast.

    python -m fallrec.training.rl.bench_policy [--threads 2] [--reps 5] [--sizes cpu paper] [--update]

Times forward+backward of the whole PolicyHead on a PPO-minibatch-sized batch, and the rollout forward (no grad)
on a num_envs-sized batch. `--update` also times one full MoEPPO.update() (all epochs) on random rollout data.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as fallrec-train: idle threads sleep (shared machine)

import argparse  # noqa: E402
import dataclasses
import statistics
import time

import torch
from tensordict import TensorDict

from fallrec.training.rl.policy import PolicyCfg, PolicyHead
from fallrec.training.rl.presets import get_preset

NUM_ACTIONS = 10


def _median_times(fns: dict, reps: int) -> dict:
    """Median wall time of each fn, interleaved round by round so load from other users hits all alike."""
    for fn in fns.values():
        fn()  # warm-up (allocations, oneDNN kernel selection)
    samples: dict = {key: [] for key in fns}
    for _ in range(reps):
        for key, fn in fns.items():
            start = time.perf_counter()
            fn()
            samples[key].append(time.perf_counter() - start)
    return {key: statistics.median(ts) for key, ts in samples.items()}


def bench_head(cfg: PolicyCfg, batch: int, rollout_batch: int, reps: int) -> dict[tuple[str, str, str], float]:
    torch.manual_seed(0)
    fns = {}
    obs = torch.randn(batch, cfg.obs_dim)
    obs_roll = torch.randn(rollout_batch, cfg.obs_dim)
    for impl in ("batched", "loop"):
        head = PolicyHead(dataclasses.replace(cfg, batched_experts=impl == "batched"), NUM_ACTIONS)
        for precision in ("fp32", "bf16"):
            bf16 = precision == "bf16"

            def train_step(head=head, bf16=bf16):
                head.zero_grad(set_to_none=True)
                with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                    out = head.forward_all(obs)
                    loss = out.actions.square().mean() + out.gate_weights.square().mean() + out.height.mean()
                loss.backward()

            def rollout_step(head=head, bf16=bf16):
                with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                    head(obs_roll)

            fns[(impl, precision, "train")] = train_step
            fns[(impl, precision, "rollout")] = rollout_step
    return _median_times(fns, reps)


def make_update(preset_name: str, bf16: bool):
    """A closure running one rollout's policy calls plus one full MoEPPO.update() on random data."""
    from fallrec.training.rl.ppo import MoEPPO

    preset = get_preset(preset_name)
    preset.algo.bf16_autocast = bf16
    n = preset.num_envs
    obs = TensorDict({"policy": torch.randn(n, 540), "critic": torch.randn(n, 70), "height": torch.rand(n, 1)}, [n])
    alg = MoEPPO.build(obs, n, NUM_ACTIONS, preset.policy, preset.algo, preset.critic_hidden)

    def one_update():
        with torch.inference_mode():
            for _ in range(preset.algo.num_steps_per_env):
                alg.act(obs)
                alg.process_env_step(obs, torch.randn(n), torch.rand(n) < 0.02, {})
            alg.compute_returns(obs)
        alg.update()

    return one_update


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--reps", type=int, default=5)
    parser.add_argument("--sizes", nargs="+", default=["cpu", "paper"], choices=["cpu", "paper"])
    parser.add_argument("--update", action="store_true", help="also time a full PPO update per preset")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {args.threads} threads")
    for size in args.sizes:
        preset = get_preset(size)
        a = preset.algo
        batch = preset.num_envs * a.num_steps_per_env // a.num_mini_batches
        reps = args.reps if size == "cpu" else max(1, args.reps // 2)
        r = bench_head(preset.policy, batch, preset.num_envs, reps)
        print(f"\n[{size}] experts {preset.policy.num_experts} x {preset.policy.expert_hidden}, "
              f"minibatch {batch}, rollout batch {preset.num_envs}")
        for phase in ("train", "rollout"):
            for impl in ("batched", "loop"):
                t32, t16 = r[(impl, "fp32", phase)], r[(impl, "bf16", phase)]
                print(f"  {phase:7s} {impl:7s} fp32 {t32 * 1e3:8.2f} ms  bf16 {t16 * 1e3:8.2f} ms  "
                      f"fp32/bf16 {t32 / t16:5.2f}")
            for precision in ("fp32", "bf16"):
                ratio = r[("loop", precision, phase)] / r[("batched", precision, phase)]
                print(f"  {phase:7s} loop/batched ({precision}) {ratio:5.2f}")
        if args.update:
            t = _median_times({p: make_update(size, p == "bf16") for p in ("fp32", "bf16")}, max(1, reps // 2))
            t32, t16 = t["fp32"], t["bf16"]
            samples = preset.num_envs * a.num_steps_per_env
            print(f"  full update ({a.num_learning_epochs} epochs x {a.num_mini_batches} minibatches, incl. rollout "
                  f"policy calls): fp32 {t32:.2f} s ({samples / t32:.0f} samples/s)  bf16 {t16:.2f} s "
                  f"({samples / t16:.0f} samples/s)  fp32/bf16 {t32 / t16:.2f}")


if __name__ == "__main__":
    main()
