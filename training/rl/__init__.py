"""Learning: the MoE actor-critic (`policy`), PPO with the auxiliary and L2C2 losses, presets, the trainer
`fallrec-train`, checkpoint files and the inference loader `load_policy` (`policy_io`), and the MoE head
micro-benchmark. Imports from sim (and planner), never from eval or app.
"""
