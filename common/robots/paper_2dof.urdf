<?xml version="1.0"?>
<!--
  The 2-DOF planar slave of Hart & Niemeyer, Table 2 (with the errata of docs/architecture.md).

  The arm lies in the world x-y plane, both joint axes along +z, and q = 0 points along +x.
  Link inertias are about each link's centre of mass (eq. 83 adds m_i r_i^2 by the parallel-axis
  theorem). Only izz matters for the planar motion; ixx/iyy are those of a slender bar so the
  tensors are physically valid.

  Gear ratio eta = 113 on both joints. The motor rotors are modelled exactly as eqs. 82-87: each is
  a body that spins at eta times its joint's rate relative to the body it is mounted on, written
  as a URDF <mimic> joint (multiplier = eta). Rotor 1 sits on the base and adds eta^2 I_m1 to m_11.
  Rotor 2 rides on link 1 at the elbow, so its absolute rate is q1' + eta q2': it adds I_m2 to m_11,
  eta I_m2 to m_12 and eta^2 I_m2 to m_22. A diagonal armature alone would miss the first two.
  The rotor masses are part of the link masses of Table 2, so the rotor bodies are massless.

  Joint effort limits are the actuator torque limits at the joint (N m), velocity limits in rad/s.
-->
<robot name="paper_2dof">
  <link name="base"/>

  <link name="link1">
    <inertial>
      <origin xyz="0.235 0 0" rpy="0 0 0"/>
      <mass value="2.328"/>
      <inertia ixx="0.0005" ixy="0" ixz="0" iyy="0.057" iyz="0" izz="0.057"/>
    </inertial>
  </link>

  <link name="link2">
    <inertial>
      <origin xyz="0.171 0 0" rpy="0 0 0"/>
      <mass value="0.939"/>
      <inertia ixx="0.0002" ixy="0" ixz="0" iyy="0.020" iyz="0" izz="0.020"/>
    </inertial>
  </link>

  <link name="rotor1">
    <inertial>
      <mass value="0"/>
      <inertia ixx="3.5105e-6" ixy="0" ixz="0" iyy="3.5105e-6" iyz="0" izz="7.021e-6"/>
    </inertial>
  </link>

  <link name="rotor2">
    <inertial>
      <mass value="0"/>
      <inertia ixx="3.5105e-6" ixy="0" ixz="0" iyy="3.5105e-6" iyz="0" izz="7.021e-6"/>
    </inertial>
  </link>

  <!-- The F/T sensor is mounted at the tip; its frame is the tool frame. -->
  <link name="tool"/>

  <joint name="joint1" type="revolute">
    <parent link="base"/>
    <child link="link1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit effort="12.0" velocity="4.0" lower="-3.1416" upper="3.1416"/>
  </joint>

  <joint name="joint2" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="0.35 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit effort="12.0" velocity="4.0" lower="-2.8" upper="2.8"/>
  </joint>

  <joint name="rotor1_joint" type="revolute">
    <parent link="base"/>
    <child link="rotor1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit effort="1" velocity="500" lower="-1e9" upper="1e9"/>
    <mimic joint="joint1" multiplier="113" offset="0"/>
  </joint>

  <joint name="rotor2_joint" type="revolute">
    <parent link="link1"/>
    <child link="rotor2"/>
    <origin xyz="0.35 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit effort="1" velocity="500" lower="-1e9" upper="1e9"/>
    <mimic joint="joint2" multiplier="113" offset="0"/>
  </joint>

  <joint name="tool_joint" type="fixed">
    <parent link="link2"/>
    <child link="tool"/>
    <origin xyz="0.35 0 0" rpy="0 0 0"/>
  </joint>
</robot>
