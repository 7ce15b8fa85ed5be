<!--
  pcx humanoid: one biped, written for pcx from the facts of the gym humanoid (MIT). Geometry, joints and motors
  as in gym: a torso of three geoms (chest capsule, head sphere, upper-waist capsule), lower waist, pelvis (butt
  capsule), two legs (thigh and shin capsules, a foot sphere), two arms (upper-arm capsule, lower-arm capsule and
  hand sphere); 13 bodies, a free root and 17 hinges (nq 24, nv 23); 17 motors with the gym gears and ctrlrange
  [-0.4, 0.4]; density 1000 (the MuJoCo default). Masses and inertias come from the geoms by MuJoCo 1.31's
  formulas (capsule = cylinder of length l + r), written as explicit <inertial>s at composition (envs/scene.py):
  39.6 kg as in the original, not the 42.1 kg that MuJoCo 3 makes of this file. Geom margin 0.001 as the
  original; the scene's pairs carry it.

  Left out against gym: the two fixed tendons (hip_y - knee), which carry no actuator, stiffness or limit there
  and so exert no force; materials; the arm camera.

  Collision pruning: no geom collides by contype/conaffinity (all 0). The scene builder (envs/scene.py) adds
  explicit <pair>s for the geoms of class "contact" only, each with the ground and each with each of the other
  agent's: the chest, the butt, the two shins, the two feet and the two hands (8 geoms: 2 x 8 ground pairs +
  8 x 8 cross pairs = 80 pairs in a two-humanoid scene; the original gym scene has 609 candidate pairs). These
  are the parts that carry a standing or fallen humanoid on the ground and that meet the other agent when they
  push, block or tackle. Head, waists, thighs and upper/lower-arm capsules do not collide, and there is no
  self-collision (you-shall-not-pass lets the head, waists and arms meet the other humanoid too:
  SceneSpec.cross_geoms).
-->
<mujoco model="humanoid">
  <compiler angle="degree" inertiafromgeom="true"/>
  <default>
    <joint armature="1" damping="1" limited="true"/>
    <geom contype="0" conaffinity="0" condim="1" margin="0.001" rgba="0.8 0.6 0.4 1"/>
    <motor ctrllimited="true" ctrlrange="-0.4 0.4"/>
    <default class="contact">
      <geom/>
    </default>
  </default>
  <worldbody>
    <body name="torso" pos="0 0 1.4">
      <freejoint name="root"/>
      <geom name="torso1" class="contact" type="capsule" size="0.07" fromto="0 -0.07 0 0 0.07 0"/>
      <geom name="head" type="sphere" size="0.09" pos="0 0 0.19"/>
      <geom name="uwaist" type="capsule" size="0.06" fromto="-0.01 -0.06 -0.12 -0.01 0.06 -0.12"/>
      <body name="lwaist" pos="-0.01 0 -0.26" quat="1 0 -0.002 0">
        <geom name="lwaist" type="capsule" size="0.06" fromto="0 -0.06 0 0 0.06 0"/>
        <joint name="abdomen_z" type="hinge" pos="0 0 0.065" axis="0 0 1" range="-45 45" armature="0.02"
               damping="5" stiffness="20"/>
        <joint name="abdomen_y" type="hinge" pos="0 0 0.065" axis="0 1 0" range="-75 30" armature="0.02"
               damping="5" stiffness="10"/>
        <body name="pelvis" pos="0 0 -0.165" quat="1 0 -0.002 0">
          <joint name="abdomen_x" type="hinge" pos="0 0 0.1" axis="1 0 0" range="-35 35" armature="0.02"
                 damping="5" stiffness="10"/>
          <geom name="butt" class="contact" type="capsule" size="0.09" fromto="-0.02 -0.07 0 -0.02 0.07 0"/>
          <body name="right_thigh" pos="0 -0.1 -0.04">
            <joint name="right_hip_x" type="hinge" axis="1 0 0" range="-25 5" armature="0.01" damping="5"
                   stiffness="10"/>
            <joint name="right_hip_z" type="hinge" axis="0 0 1" range="-60 35" armature="0.01" damping="5"
                   stiffness="10"/>
            <joint name="right_hip_y" type="hinge" axis="0 1 0" range="-110 20" armature="0.008" damping="5"
                   stiffness="20"/>
            <geom name="right_thigh1" type="capsule" size="0.06" fromto="0 0 0 0 0.01 -0.34"/>
            <body name="right_shin" pos="0 0.01 -0.403">
              <joint name="right_knee" type="hinge" pos="0 0 0.02" axis="0 -1 0" range="-160 -2"
                     armature="0.006"/>
              <geom name="right_shin1" class="contact" type="capsule" size="0.049" fromto="0 0 0 0 0 -0.3"/>
              <body name="right_foot" pos="0 0 -0.45">
                <geom name="right_foot" class="contact" type="sphere" size="0.075" pos="0 0 0.1"/>
              </body>
            </body>
          </body>
          <body name="left_thigh" pos="0 0.1 -0.04">
            <joint name="left_hip_x" type="hinge" axis="-1 0 0" range="-25 5" armature="0.01" damping="5"
                   stiffness="10"/>
            <joint name="left_hip_z" type="hinge" axis="0 0 -1" range="-60 35" armature="0.01" damping="5"
                   stiffness="10"/>
            <joint name="left_hip_y" type="hinge" axis="0 1 0" range="-120 20" armature="0.01" damping="5"
                   stiffness="20"/>
            <geom name="left_thigh1" type="capsule" size="0.06" fromto="0 0 0 0 -0.01 -0.34"/>
            <body name="left_shin" pos="0 -0.01 -0.403">
              <joint name="left_knee" type="hinge" pos="0 0 0.02" axis="0 -1 0" range="-160 -2"
                     armature="0.006" stiffness="1"/>
              <geom name="left_shin1" class="contact" type="capsule" size="0.049" fromto="0 0 0 0 0 -0.3"/>
              <body name="left_foot" pos="0 0 -0.45">
                <geom name="left_foot" class="contact" type="sphere" size="0.075" pos="0 0 0.1"/>
              </body>
            </body>
          </body>
        </body>
      </body>
      <body name="right_upper_arm" pos="0 -0.17 0.06">
        <joint name="right_shoulder1" type="hinge" axis="2 1 1" range="-85 60" armature="0.0068" stiffness="1"/>
        <joint name="right_shoulder2" type="hinge" axis="0 -1 1" range="-85 60" armature="0.0051" stiffness="1"/>
        <geom name="right_uarm1" type="capsule" size="0.04 0.16" fromto="0 0 0 0.16 -0.16 -0.16"/>
        <body name="right_lower_arm" pos="0.18 -0.18 -0.18">
          <joint name="right_elbow" type="hinge" axis="0 -1 1" range="-90 50" armature="0.0028" stiffness="0"/>
          <geom name="right_larm" type="capsule" size="0.031" fromto="0.01 0.01 0.01 0.17 0.17 0.17"/>
          <geom name="right_hand" class="contact" type="sphere" size="0.04" pos="0.18 0.18 0.18"/>
        </body>
      </body>
      <body name="left_upper_arm" pos="0 0.17 0.06">
        <joint name="left_shoulder1" type="hinge" axis="2 -1 1" range="-60 85" armature="0.0068" stiffness="1"/>
        <joint name="left_shoulder2" type="hinge" axis="0 1 1" range="-60 85" armature="0.0051" stiffness="1"/>
        <geom name="left_uarm1" type="capsule" size="0.04 0.16" fromto="0 0 0 0.16 0.16 -0.16"/>
        <body name="left_lower_arm" pos="0.18 0.18 -0.18">
          <joint name="left_elbow" type="hinge" axis="0 -1 -1" range="-90 50" armature="0.0028" stiffness="0"/>
          <geom name="left_larm" type="capsule" size="0.031" fromto="0.01 -0.01 0.01 0.17 -0.17 0.17"/>
          <geom name="left_hand" class="contact" type="sphere" size="0.04" pos="0.18 -0.18 0.18"/>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="abdomen_y" joint="abdomen_y" gear="100"/>
    <motor name="abdomen_z" joint="abdomen_z" gear="100"/>
    <motor name="abdomen_x" joint="abdomen_x" gear="100"/>
    <motor name="right_hip_x" joint="right_hip_x" gear="100"/>
    <motor name="right_hip_z" joint="right_hip_z" gear="100"/>
    <motor name="right_hip_y" joint="right_hip_y" gear="300"/>
    <motor name="right_knee" joint="right_knee" gear="200"/>
    <motor name="left_hip_x" joint="left_hip_x" gear="100"/>
    <motor name="left_hip_z" joint="left_hip_z" gear="100"/>
    <motor name="left_hip_y" joint="left_hip_y" gear="300"/>
    <motor name="left_knee" joint="left_knee" gear="200"/>
    <motor name="right_shoulder1" joint="right_shoulder1" gear="25"/>
    <motor name="right_shoulder2" joint="right_shoulder2" gear="25"/>
    <motor name="right_elbow" joint="right_elbow" gear="25"/>
    <motor name="left_shoulder1" joint="left_shoulder1" gear="25"/>
    <motor name="left_shoulder2" joint="left_shoulder2" gear="25"/>
    <motor name="left_elbow" joint="left_elbow" gear="25"/>
  </actuator>
</mujoco>
