"""Drive the hardware emulator through rosbridge, as the console drives a real robot.

The emulator (``softarm emulate-hardware``) serves the rosbridge protocol and publishes what the
Grub's boards would: raw chamber pressures and an IMU on the link. It runs in a process of its
own; ``HardwarePlant`` connects to it with the shipped example hardware file and is the same
plant interface as the simulator: ``read()`` backs the joint angle out of the IMU, ``write()``
sends desired pressures (clamped, rate-limited, after a heartbeat). Here the p+ chamber is
inflated for a while and the measured angle is compared with the emulator's true one.

    python examples/drive_the_emulator.py [--duration 2] [--p-plus-kpa 100]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from plant import Command
from plant.hardware.config import example_path, load_hardware_config
from plant.hardware.emulator_process import EmulatorProcess
from plant.hardware.plant import HardwarePlant

RATE_HZ = 100.0  # commands per second, as the console sends them to the Grub


def main(argv: list[str] | None = None) -> int:
    """Inflate the Grub's p+ chamber through rosbridge and print measured against true angles."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=2.0, help="wall seconds of commands (default %(default)s)")
    parser.add_argument("--p-plus-kpa", type=float, default=100.0, help="desired p+ pressure (default %(default)s)")
    args = parser.parse_args(argv)

    config = load_hardware_config(example_path("grub"))
    emulator = EmulatorProcess("grub", config, port=0).start()  # a free port: the robot's rosbridge
    try:
        config = config.model_copy(update={"rosbridge": config.rosbridge.model_copy(update={"port": emulator.port})})
        hardware = HardwarePlant(config)
        try:
            print(f"connected to the emulator on port {emulator.port}: {hardware.info.joint_names}")
            u = np.array([args.p_plus_kpa, 0.0])  # [p_des+, p_des-], kPa
            start = time.monotonic()
            next_report = start
            while (now := time.monotonic()) - start < args.duration:
                status = hardware.write(Command(u))
                if now >= next_report:
                    m = hardware.read()
                    true_deg = float(np.rad2deg(emulator.sim_state()[1]))  # [qd, q, p+, p-]
                    print(f"t = {now - start:4.2f} s: q measured {np.rad2deg(m.q_rad[0]):7.2f} deg, "
                          f"true {true_deg:7.2f} deg, p+ {m.p_plus_kpa[0]:6.1f} kPa, write ok: {status.ok}")
                    next_report += 0.5
                time.sleep(1.0 / RATE_HZ)
        finally:
            hardware.close()
    finally:
        emulator.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
