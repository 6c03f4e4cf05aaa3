<?xml version="1.0"?>
<robot name="vservo">
  <material name="arm"><color rgba="0.75 0.75 0.78 1"/></material>
  <material name="head"><color rgba="0.2 0.2 0.25 1"/></material>
  <material name="led"><color rgba="1 0.1 0.1 1"/></material>
  <link name="W">
  </link>
  <link name="model/head_pan_link">
  </link>
  <joint name="head_pan" type="revolute">
    <parent link="W"/>
    <child link="model/head_pan_link"/>
    <origin xyz="0.000000000 0.000000000 0.000000000" rpy="0.000000000000 -0.000000000000 0.000000000000"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1.570796327" upper="1.570796327" effort="100" velocity="3"/>
  </joint>
  <link name="model/C">
  </link>
  <joint name="head_tilt" type="revolute">
    <parent link="model/head_pan_link"/>
    <child link="model/C"/>
    <origin xyz="0.000000000 0.000000000 0.000000000" rpy="0.000000000000 -0.000000000000 0.000000000000"/>
    <axis xyz="-1 0 0"/>
    <limit lower="-1.570796327" upper="1.570796327" effort="100" velocity="3"/>
  </joint>
  <link name="model/L">
    <visual><origin xyz="0.000000000 0.000000000 -0.030000000" rpy="0.000000000000 -0.000000000000 0.000000000000"/><geometry><box size="0.04 0.04 0.06"/></geometry><material name="head"/></visual>
  </link>
  <joint name="C_to_L" type="fixed">
    <parent link="model/C"/>
    <child link="model/L"/>
    <origin xyz="-0.095000000 0.000000000 0.000000000" rpy="0.000000000000 0.160000000000 0.000000000000"/>
  </joint>
  <link name="model/R">
    <visual><origin xyz="0.000000000 0.000000000 -0.030000000" rpy="0.000000000000 -0.000000000000 0.000000000000"/><geometry><box size="0.04 0.04 0.06"/></geometry><material name="head"/></visual>
  </link>
  <joint name="C_to_R" type="fixed">
    <parent link="model/C"/>
    <child link="model/R"/>
    <origin xyz="0.095000000 0.000000000 0.000000000" rpy="0.000000000000 -0.160000000000 0.000000000000"/>
  </joint>
  <link name="model/B">
  </link>
  <joint name="mount" type="fixed">
    <parent link="W"/>
    <child link="model/B"/>
    <origin xyz="0.251499910 0.927822139 -0.031843725" rpy="0.919794827357 -1.545796561184 0.636000718148"/>
  </joint>
  <link name="model/link1">
    <visual><origin xyz="0.000000000 0.000000000 0.335915000" rpy="0.000000000000 -0.000000000000 0.000000000000"/><geometry><cylinder radius="0.03" length="0.671830"/></geometry><material name="arm"/></visual>
  </link>
  <joint name="joint1" type="revolute">
    <parent link="model/B"/>
    <child link="model/link1"/>
    <origin xyz="0.000000000 0.000000000 0.000000000" rpy="0.000000000000 -0.000000000000 0.000000000000"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.792526803" upper="2.792526803" effort="100" velocity="3"/>
  </joint>
  <link name="model/link2">
    <visual><origin xyz="0.215900000 0.000000000 0.000000000" rpy="0.000000000000 1.570796326795 0.000000000000"/><geometry><cylinder radius="0.03" length="0.431800"/></geometry><material name="arm"/></visual>
  </link>
  <joint name="joint2" type="revolute">
    <parent link="model/link1"/>
    <child link="model/link2"/>
    <origin xyz="0.000000000 0.000000000 0.671830000" rpy="1.570796326795 -0.000000000000 0.000000000000"/>
    <axis xyz="0 0 1"/>
    <limit lower="-0.785398163" upper="3.926990817" effort="100" velocity="3"/>
  </joint>
  <link name="model/link3">
    <visual><origin xyz="0.000000000 0.000000000 0.075025000" rpy="0.000000000000 -0.000000000000 0.000000000000"/><geometry><cylinder radius="0.03" length="0.150050"/></geometry><material name="arm"/></visual>
    <visual><origin xyz="0.010150000 0.000000000 0.150050000" rpy="0.000000000000 1.570796326795 0.000000000000"/><geometry><cylinder radius="0.03" length="0.020300"/></geometry><material name="arm"/></visual>
  </link>
  <joint name="joint3" type="revolute">
    <parent link="model/link2"/>
    <child link="model/link3"/>
    <origin xyz="0.431800000 0.000000000 0.000000000" rpy="0.000000000000 -0.000000000000 0.000000000000"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.926990817" upper="0.785398163" effort="100" velocity="3"/>
  </joint>
  <link name="model/link4">
    <visual><origin xyz="0.000000000 0.000000000 0.215900000" rpy="0.000000000000 -0.000000000000 0.000000000000"/><geometry><cylinder radius="0.03" length="0.431800"/></geometry><material name="arm"/></visual>
  </link>
  <joint name="joint4" type="revolute">
    <parent link="model/link3"/>
    <child link="model/link4"/>
    <origin xyz="0.020300000 0.000000000 0.150050000" rpy="-1.570796326795 0.000000000000 0.000000000000"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.919862177" upper="2.967059728" effort="100" velocity="3"/>
  </joint>
  <link name="model/link5">
  </link>
  <joint name="joint5" type="revolute">
    <parent link="model/link4"/>
    <child link="model/link5"/>
    <origin xyz="0.000000000 0.000000000 0.431800000" rpy="1.570796326795 -0.000000000000 0.000000000000"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.745329252" upper="1.745329252" effort="100" velocity="3"/>
  </joint>
  <link name="model/link6">
  </link>
  <joint name="joint6" type="revolute">
    <parent link="model/link5"/>
    <child link="model/link6"/>
    <origin xyz="0.000000000 0.000000000 0.000000000" rpy="-1.570796326795 0.000000000000 0.000000000000"/>
    <axis xyz="0 0 1"/>
    <limit lower="-4.642575810" upper="4.642575810" effort="100" velocity="3"/>
  </joint>
  <link name="model/E">
    <visual><origin xyz="-0.005000000 0.000000000 0.020000000" rpy="0.000000000000 -0.000000000000 0.000000000000"/><geometry><box size="0.0340 0.0300 0.0300"/></geometry><material name="arm"/></visual>
    <visual><origin xyz="-0.006000000 0.000000000 0.055000000" rpy="0.000000000000 -0.000000000000 0.000000000000"/><geometry><box size="0.0280 0.0900 0.0900"/></geometry><material name="arm"/></visual>
    <visual><origin xyz="-0.002000000 -0.035000000 0.134000000" rpy="0.000000000000 -0.000000000000 0.000000000000"/><geometry><box size="0.0180 0.0160 0.0680"/></geometry><material name="arm"/></visual>
    <visual><origin xyz="-0.002000000 0.035000000 0.134000000" rpy="0.000000000000 -0.000000000000 0.000000000000"/><geometry><box size="0.0180 0.0160 0.0680"/></geometry><material name="arm"/></visual>
    <visual><origin xyz="0.030000000 0.000000000 0.020000000" rpy="0.000000000000 -0.000000000000 0.000000000000"/><geometry><sphere radius="0.004"/></geometry><material name="led"/></visual>
    <visual><origin xyz="0.020000000 0.025000000 0.060000000" rpy="0.000000000000 -0.000000000000 0.000000000000"/><geometry><sphere radius="0.004"/></geometry><material name="led"/></visual>
    <visual><origin xyz="0.010000000 -0.035000000 0.160000000" rpy="0.000000000000 -0.000000000000 0.000000000000"/><geometry><sphere radius="0.004"/></geometry><material name="led"/></visual>
    <visual><origin xyz="0.010000000 -0.035000000 0.125000000" rpy="0.000000000000 -0.000000000000 0.000000000000"/><geometry><sphere radius="0.004"/></geometry><material name="led"/></visual>
    <visual><origin xyz="0.010000000 0.035000000 0.160000000" rpy="0.000000000000 -0.000000000000 0.000000000000"/><geometry><sphere radius="0.004"/></geometry><material name="led"/></visual>
    <visual><origin xyz="0.010000000 0.035000000 0.125000000" rpy="0.000000000000 -0.000000000000 0.000000000000"/><geometry><sphere radius="0.004"/></geometry><material name="led"/></visual>
  </link>
  <joint name="flange" type="fixed">
    <parent link="model/link6"/>
    <child link="model/E"/>
    <origin xyz="0.000000000 0.000000000 0.000000000" rpy="0.000000000000 -0.000000000000 0.000000000000"/>
  </joint>
  <link name="model/G">
  </link>
  <joint name="grasp" type="fixed">
    <parent link="model/E"/>
    <child link="model/G"/>
    <origin xyz="0.010000000 0.000000000 0.160000000" rpy="0.000000000000 -0.000000000000 0.000000000000"/>
  </joint>
</robot>
