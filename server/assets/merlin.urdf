<?xml version="1.0"?>
<!--
  merlin.urdf: a six-axis arm in the manner of the American Robot Merlin used by the source
  report (CMU-RI-TR-90-24, section 8): PUMA-like, six revolute joints, spherical wrist.
  The dimensions are ours, chosen so that the flange reaches the report's mock-up docking region
  (flange z axis up, 0.80-1.10 m above the base, x 0.4-0.8 m, y -0.3-0.3 m, tilt +-5 deg) well
  inside the joint limits; they are not the Merlin's catalogue figures.

  Frames: base_link z up. At zero joints the upper arm stands vertical, the forearm points
  along base +x and the flange z axis points along base +x.
    shoulder (joint2 axis)  : height 0.38 m, offset 0.20 m along +y from joint1 axis
    upper arm               : 0.48 m (joint2 -> joint3), elbow steps back 0.10 m along -y
    elbow offset            : 0.03 m (forearm axis above the elbow axis)
    forearm                 : 0.70 m (joint3 -> wrist centre, along the forearm axis)
    wrist centre -> flange  : 0.10 m
  Joints 4, 5, 6 intersect at the wrist centre; joints 2 and 3 are parallel.
  Velocity limits are those of a geared 1980s arm (about 70-200 deg/s).
  Collision geometry: boxes, cylinders (URDF convention: axis along the shape frame's z) and
  spheres in link frames; visual geometry uses the same primitives.
-->
<robot name="merlin">
  <material name="arm_grey"><color rgba="0.72 0.72 0.75 1.0"/></material>
  <material name="arm_orange"><color rgba="0.93 0.55 0.14 1.0"/></material>
  <material name="arm_dark"><color rgba="0.25 0.25 0.28 1.0"/></material>

  <link name="base_link">
    <visual>
      <origin xyz="0 0 0.10" rpy="0 0 0"/>
      <geometry><cylinder radius="0.16" length="0.20"/></geometry>
      <material name="arm_dark"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.10" rpy="0 0 0"/>
      <geometry><cylinder radius="0.16" length="0.20"/></geometry>
    </collision>
  </link>

  <joint name="joint1" type="revolute">
    <origin xyz="0 0 0.20" rpy="0 0 0"/>
    <parent link="base_link"/>
    <child link="link1"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.9670597283903604" upper="2.9670597283903604" effort="400" velocity="1.2"/>
  </joint>

  <!-- turret: joint1 at its foot, shoulder hub on its +y side -->
  <link name="link1">
    <visual>
      <origin xyz="0 0 0.09" rpy="0 0 0"/>
      <geometry><cylinder radius="0.12" length="0.18"/></geometry>
      <material name="arm_grey"/>
    </visual>
    <visual>
      <origin xyz="0 0.09 0.18" rpy="1.5707963267948966 0 0"/>
      <geometry><cylinder radius="0.09" length="0.12"/></geometry>
      <material name="arm_grey"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.09" rpy="0 0 0"/>
      <geometry><cylinder radius="0.12" length="0.18"/></geometry>
    </collision>
    <collision>
      <origin xyz="0 0.09 0.18" rpy="1.5707963267948966 0 0"/>
      <geometry><cylinder radius="0.09" length="0.12"/></geometry>
    </collision>
  </link>

  <joint name="joint2" type="revolute">
    <origin xyz="0 0.20 0.18" rpy="0 0 0"/>
    <parent link="link1"/>
    <child link="link2"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.0943951023931953" upper="2.0943951023931953" effort="400" velocity="1.2"/>
  </joint>

  <!-- upper arm: shoulder at the origin, elbow 0.48 m up its z axis -->
  <link name="link2">
    <visual>
      <origin xyz="0 0 0.24" rpy="0 0 0"/>
      <geometry><box size="0.12 0.10 0.60"/></geometry>
      <material name="arm_orange"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.24" rpy="0 0 0"/>
      <geometry><box size="0.12 0.10 0.60"/></geometry>
    </collision>
  </link>

  <joint name="joint3" type="revolute">
    <origin xyz="0 -0.10 0.48" rpy="0 0 0"/>
    <parent link="link2"/>
    <child link="link3"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.6179938779914944" upper="1.3962634015954636" effort="250" velocity="1.5"/>
  </joint>

  <!-- elbow housing: elbow axis at the origin, forearm roll bearing 0.12 m along +x -->
  <link name="link3">
    <visual>
      <origin xyz="0.02 0 0.015" rpy="0 0 0"/>
      <geometry><box size="0.20 0.10 0.15"/></geometry>
      <material name="arm_grey"/>
    </visual>
    <collision>
      <origin xyz="0.02 0 0.015" rpy="0 0 0"/>
      <geometry><box size="0.20 0.10 0.15"/></geometry>
    </collision>
  </link>

  <joint name="joint4" type="revolute">
    <origin xyz="0.12 0 0.03" rpy="0 0 0"/>
    <parent link="link3"/>
    <child link="link4"/>
    <axis xyz="1 0 0"/>
    <limit lower="-4.71238898038469" upper="4.71238898038469" effort="80" velocity="2.5"/>
  </joint>

  <!-- forearm: a tube along +x, wrist centre 0.58 m further on -->
  <link name="link4">
    <visual>
      <origin xyz="0.26 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.05" length="0.52"/></geometry>
      <material name="arm_orange"/>
    </visual>
    <collision>
      <origin xyz="0.26 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.05" length="0.52"/></geometry>
    </collision>
  </link>

  <joint name="joint5" type="revolute">
    <origin xyz="0.58 0 0" rpy="0 0 0"/>
    <parent link="link4"/>
    <child link="link5"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.356194490192345" upper="2.356194490192345" effort="60" velocity="2.5"/>
  </joint>

  <!-- wrist: pitch housing around the wrist centre -->
  <link name="link5">
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><sphere radius="0.06"/></geometry>
      <material name="arm_grey"/>
    </visual>
    <collision>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><sphere radius="0.06"/></geometry>
    </collision>
  </link>

  <joint name="joint6" type="revolute">
    <origin xyz="0.05 0 0" rpy="0 0 0"/>
    <parent link="link5"/>
    <child link="link6"/>
    <axis xyz="1 0 0"/>
    <limit lower="-4.71238898038469" upper="4.71238898038469" effort="40" velocity="3.5"/>
  </joint>

  <!-- tool roll: a short cylinder up to the flange -->
  <link name="link6">
    <visual>
      <origin xyz="0.025 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.04" length="0.05"/></geometry>
      <material name="arm_dark"/>
    </visual>
    <collision>
      <origin xyz="0.025 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.04" length="0.05"/></geometry>
    </collision>
  </link>

  <!-- flange: z axis along the tool roll axis, x axis along base -z at zero joints -->
  <joint name="flange_joint" type="fixed">
    <origin xyz="0.05 0 0" rpy="0 1.5707963267948966 0"/>
    <parent link="link6"/>
    <child link="flange"/>
  </joint>

  <link name="flange">
    <visual>
      <origin xyz="0 0 -0.005" rpy="0 0 0"/>
      <geometry><cylinder radius="0.05" length="0.01"/></geometry>
      <material name="arm_dark"/>
    </visual>
    <collision>
      <origin xyz="0 0 -0.005" rpy="0 0 0"/>
      <geometry><cylinder radius="0.05" length="0.01"/></geometry>
    </collision>
  </link>
</robot>
