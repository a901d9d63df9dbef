<?xml version="1.0"?>
<!--
  The Grub: a 1-DoF inflatable joint (Pneubotics), modelled as an inverted
  pendulum with q = 0 pointing straight up (thesis Sec 2.1.1, 4.1).
  Numbers and where they come from:
  - link mass 0.4536 kg: thesis ("the Grub's link weighs about one pound").
  - CoM 0.17568 m from the joint: derived from the thesis's simulated inertias,
    0.047 kg m^2 without payload and 0.089 with 3 lb (1.3608 kg) at the CoM:
    1.3608 r^2 = 0.089 - 0.047  =>  r = 0.17568 m.
  - rotational inertia about the CoM 0.033 kg m^2: derived so that the inertia
    about the joint is the thesis's 0.047 (0.033 + 0.4536 * 0.17568^2).
  - link length 0.271 m: assumed (the thesis's hardware estimate, ~0.1 kg m^2
    for 3 lb as a point mass at the end of the link, gives sqrt(0.1/1.3608)).
  - radius 0.09 m: assumed (visual only; an inflated fabric cylinder).
  Joint axis y, link along +z, gravity along -z.
-->
<robot name="grub">
  <link name="grub_base">
    <visual>
      <origin xyz="0 0 -0.04" rpy="0 0 0"/>
      <geometry><box size="0.30 0.24 0.08"/></geometry>
      <material name="base_grey"><color rgba="0.35 0.35 0.38 1"/></material>
    </visual>
  </link>
  <joint name="grub_joint" type="revolute">
    <parent link="grub_base"/>
    <child link="grub_link"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <!-- +-90 deg: assumed (the chambers cannot fold the link past horizontal) -->
    <limit lower="-1.5708" upper="1.5708" effort="30" velocity="10"/>
  </joint>
  <link name="grub_link">
    <inertial>
      <origin xyz="0 0 0.17568357" rpy="0 0 0"/>
      <mass value="0.45359237"/>
      <inertia ixx="0.033" ixy="0" ixz="0" iyy="0.033" iyz="0" izz="0.0037"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.1355" rpy="0 0 0"/>
      <geometry><cylinder radius="0.09" length="0.271"/></geometry>
      <material name="fabric_white"><color rgba="0.92 0.92 0.88 1"/></material>
    </visual>
  </link>
  <joint name="grub_tip_joint" type="fixed">
    <parent link="grub_link"/>
    <child link="grub_tip"/>
    <origin xyz="0 0 0.271" rpy="0 0 0"/>
  </joint>
  <link name="grub_tip"/>
</robot>
