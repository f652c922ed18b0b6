"""The simulator side: robot descriptions, the batched MuJoCo env (`FallRecoveryEnv`), its configs, rewards,
curricula, domain randomization, latency, resets and sensor snapshots, and the env-vs-raw-rollout benchmark
`fallrec-bench`. Imports nothing from planner, rl, eval or app.
"""
