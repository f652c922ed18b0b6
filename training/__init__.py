"""Simulation, control and learning for fallrec, usable without a browser, in four rooms.

    sim      the robot, the batched MuJoCo env, rewards, curricula, randomization, resets, configs
    planner  predictive-sampling controller on the true simulator state (privileged)
    rl       the MoE policy, PPO and its auxiliary losses, presets, the trainer, checkpoints
    eval     trials, Table III metrics, reports and training curves

Dependencies point one way: sim <- planner <- rl <- eval (a room imports only from the rooms left of it).
fallrec.app imports from these rooms, never the reverse. tests/test_layout.py checks both, and that there
are no import cycles.
"""
