"""Real hardware: the lab's robots as seen over ROS (rosbridge).

The lab's arms run ROS (thesis Sec 2.1.1, Fig 2.4): embedded boards publish
the chamber pressures at about 1 kHz, a low-level node runs the PID pressure
loops and takes desired pressures, the Grub's joint angle comes from an IMU
on its link, King Louie's joint angles are backed out of HTC Vive trackers
on its links, and Baxter publishes ``sensor_msgs/JointState``.

- :mod:`plant.hardware.config`: the TOML hardware file of one robot (topics,
  pressure-sensor calibration, chamber mapping, sensor mounts, safety limits).
- :mod:`plant.hardware.kinematics`: sensor poses from joint angles and back
  (IMU / tracker kinematics through the arm's URDF), the zero-pose
  calibration and the joint-velocity filter.
"""
