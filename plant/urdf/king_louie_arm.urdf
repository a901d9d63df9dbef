<?xml version="1.0"?>
<!--
  One 4-DoF inflatable arm of the humanoid King Louie (Pneubotics), written
  for softarm. q = 0 is the arm hanging straight down (-z); gravity along -z.
  This is the left arm: the torso lies on its -y side, so positive abduction
  (joint 1, axis x) lifts the arm away from it. Joints 2-4 flex the shoulder, elbow
  and wrist in one plane (axis y), so link 2 carries the rest of the arm.
  Numbers and where they come from:
  - total mass 2.27 kg: thesis ("the arm itself weighs about five pounds").
  - the split 0.30 / 0.95 / 0.62 / 0.40 kg: assumed (mass roughly in
    proportion to each link's inflated volume).
  - lengths 0.10 / 0.30 / 0.28 / 0.14 m and radii 0.07 / 0.075 / 0.06 / 0.05 m:
    assumed (human-scale arm of an adult-size inflatable humanoid).
  - inertias: thin cylindrical shells (fabric skins): Ixx = Iyy =
    m (r^2/2 + L^2/12), Izz = m r^2 about the CoM at mid-length.
  - joint limits +-90 deg (shoulder flexion -45..135 deg): assumed.
  The payload (up to 3 lb, thesis) is added by softarm as a point mass at
  kl_hand_tip, 0.16 m past the wrist.
-->
<robot name="king_louie_arm">
  <link name="kl_torso">
    <visual>
      <origin xyz="0 -0.22 -0.15" rpy="0 0 0"/>
      <geometry><box size="0.30 0.36 0.45"/></geometry>
      <material name="torso_red"><color rgba="0.70 0.18 0.16 1"/></material>
    </visual>
  </link>

  <joint name="kl_shoulder_abduction" type="revolute">
    <parent link="kl_torso"/>
    <child link="kl_shoulder"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="-1.5708" upper="1.5708" effort="30" velocity="10"/>
  </joint>
  <link name="kl_shoulder">
    <inertial>
      <origin xyz="0 0 -0.05" rpy="0 0 0"/>
      <mass value="0.30"/>
      <inertia ixx="0.000985" ixy="0" ixz="0" iyy="0.000985" iyz="0" izz="0.001470"/>
    </inertial>
    <visual>
      <origin xyz="0 0 -0.05" rpy="0 0 0"/>
      <geometry><cylinder radius="0.07" length="0.10"/></geometry>
      <material name="fabric_white"><color rgba="0.92 0.92 0.88 1"/></material>
    </visual>
  </link>

  <joint name="kl_shoulder_flexion" type="revolute">
    <parent link="kl_shoulder"/>
    <child link="kl_upper_arm"/>
    <origin xyz="0 0 -0.10" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-0.7854" upper="2.3562" effort="30" velocity="10"/>
  </joint>
  <link name="kl_upper_arm">
    <inertial>
      <origin xyz="0 0 -0.15" rpy="0 0 0"/>
      <mass value="0.95"/>
      <inertia ixx="0.009797" ixy="0" ixz="0" iyy="0.009797" iyz="0" izz="0.005344"/>
    </inertial>
    <visual>
      <origin xyz="0 0 -0.15" rpy="0 0 0"/>
      <geometry><cylinder radius="0.075" length="0.30"/></geometry>
      <material name="fabric_white"><color rgba="0.92 0.92 0.88 1"/></material>
    </visual>
  </link>

  <joint name="kl_elbow" type="revolute">
    <parent link="kl_upper_arm"/>
    <child link="kl_forearm"/>
    <origin xyz="0 0 -0.30" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1.5708" upper="1.5708" effort="30" velocity="10"/>
  </joint>
  <link name="kl_forearm">
    <inertial>
      <origin xyz="0 0 -0.14" rpy="0 0 0"/>
      <mass value="0.62"/>
      <inertia ixx="0.005167" ixy="0" ixz="0" iyy="0.005167" iyz="0" izz="0.002232"/>
    </inertial>
    <visual>
      <origin xyz="0 0 -0.14" rpy="0 0 0"/>
      <geometry><cylinder radius="0.06" length="0.28"/></geometry>
      <material name="fabric_white"><color rgba="0.92 0.92 0.88 1"/></material>
    </visual>
  </link>

  <joint name="kl_wrist" type="revolute">
    <parent link="kl_forearm"/>
    <child link="kl_hand"/>
    <origin xyz="0 0 -0.28" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1.5708" upper="1.5708" effort="30" velocity="10"/>
  </joint>
  <link name="kl_hand">
    <inertial>
      <origin xyz="0 0 -0.07" rpy="0 0 0"/>
      <mass value="0.40"/>
      <inertia ixx="0.001153" ixy="0" ixz="0" iyy="0.001153" iyz="0" izz="0.001000"/>
    </inertial>
    <visual>
      <origin xyz="0 0 -0.07" rpy="0 0 0"/>
      <geometry><cylinder radius="0.05" length="0.14"/></geometry>
      <material name="fabric_white"><color rgba="0.92 0.92 0.88 1"/></material>
    </visual>
  </link>

  <joint name="kl_hand_tip_joint" type="fixed">
    <parent link="kl_hand"/>
    <child link="kl_hand_tip"/>
    <origin xyz="0 0 -0.16" rpy="0 0 0"/>
  </joint>
  <link name="kl_hand_tip"/>
</robot>
