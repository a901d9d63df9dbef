"""What runs and shows: the real-time loop, the FastAPI server, the viser view, the CLI.

``console`` is the only package that owns time and threads (see docs/architecture.md). Its
modules, one concept each:

- :mod:`console.runtime`: :class:`~console.runtime.Runtime`, the simulated plant
  stepped in real time in its own thread.
- :mod:`console.control`: the closed loop inside it: controller modes, gains
  handed over between ticks, control ticks, faults.
- :mod:`console.goal`: the live goal script (steps, sines, typed scripts) and
  its start / stop.
- :mod:`console.viewer`: :class:`~console.viewer.Viewer`, the viser 3D view and GUI.
- :mod:`console.app`: :func:`~console.app.create_app`, the FastAPI REST API and
  operator page.
- :mod:`console.serve`: runs the three together until SIGINT/SIGTERM.
- :mod:`console.cli`: the ``softarm`` command line.
- :mod:`console.experiments`: headless experiments (TOML, runner, report).
- :mod:`console.bench`: ``softarm bench``.
- :mod:`console.recording`: rerun recordings of runs.

Nothing is imported here, so ``softarm`` can set environment variables (BLAS
threads) before numpy loads.
"""
