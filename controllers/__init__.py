"""softarm's controllers: what decides.

Pure and hardware-agnostic: no threads, no clocks, no I/O. Linearizations of
the plant models (Taylor-Series, Fixed-State, Coupling-Torque; thesis Ch 3),
their discretization, and the MPC built on them.
"""
