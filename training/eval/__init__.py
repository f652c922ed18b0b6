"""Evaluation: `fallrec-eval` (trials on FallRecoveryEnv, pushes, stress suites), Table III metrics, the
markdown/JSON/plotly report and training curves. Imports from sim, planner and rl, never from app.
"""
