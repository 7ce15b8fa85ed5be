<!--
  pcx ant: one quadruped, written for pcx from the facts of the gym ant (MIT): torso sphere of radius 0.25,
  four legs of three capsules each (hip segment, thigh, shin), hinge hips about z (+-30 deg) and hinge ankles,
  density 5, friction 1 / 0.5 / 0.5, 8 motors of gear 150 with ctrlrange [-1, 1]. nq 15, nv 14, 13 bodies.
  Masses and inertias: MuJoCo 1.31's from the geoms (0.878 kg, not MuJoCo 3's 0.911), set at composition by
  envs/scene.py; geom margin 0.01 as the original, carried by the scene's pairs.

  Collision pruning: no geom collides by contype/conaffinity (all 0). The scene builder (envs/scene.py) adds
  explicit <pair>s for the geoms of class "contact" only: the torso and the four shins (the parts that touch
  the ground and the opponent). Legs never touch their own body in this game, so there is no self-collision.
-->
<mujoco model="ant">
  <compiler angle="degree" inertiafromgeom="true"/>
  <default>
    <joint armature="1" damping="1" limited="true"/>
    <geom contype="0" conaffinity="0" condim="3" density="5.0" friction="1 0.5 0.5" margin="0.01"
          rgba="0.8 0.6 0.4 1"/>
    <motor ctrllimited="true" ctrlrange="-1 1" gear="150"/>
    <default class="contact">
      <geom/>
    </default>
  </default>
  <worldbody>
    <body name="torso" pos="0 0 0.75">
      <freejoint name="root"/>
      <geom name="torso" class="contact" type="sphere" size="0.25" pos="0 0 0"/>
      <body name="front_left_leg">
        <geom name="front_left_hip" type="capsule" size="0.08" fromto="0 0 0 0.2 0.2 0"/>
        <body name="front_left_thigh" pos="0.2 0.2 0">
          <joint name="hip_1" type="hinge" axis="0 0 1" range="-30 30"/>
          <geom name="front_left_thigh" type="capsule" size="0.08" fromto="0 0 0 0.2 0.2 0"/>
          <body name="front_left_shin" pos="0.2 0.2 0">
            <joint name="ankle_1" type="hinge" axis="-1 1 0" range="30 70"/>
            <geom name="front_left_shin" class="contact" type="capsule" size="0.08" fromto="0 0 0 0.4 0.4 0"/>
          </body>
        </body>
      </body>
      <body name="front_right_leg">
        <geom name="front_right_hip" type="capsule" size="0.08" fromto="0 0 0 -0.2 0.2 0"/>
        <body name="front_right_thigh" pos="-0.2 0.2 0">
          <joint name="hip_2" type="hinge" axis="0 0 1" range="-30 30"/>
          <geom name="front_right_thigh" type="capsule" size="0.08" fromto="0 0 0 -0.2 0.2 0"/>
          <body name="front_right_shin" pos="-0.2 0.2 0">
            <joint name="ankle_2" type="hinge" axis="1 1 0" range="-70 -30"/>
            <geom name="front_right_shin" class="contact" type="capsule" size="0.08" fromto="0 0 0 -0.4 0.4 0"/>
          </body>
        </body>
      </body>
      <body name="back_left_leg">
        <geom name="back_left_hip" type="capsule" size="0.08" fromto="0 0 0 -0.2 -0.2 0"/>
        <body name="back_left_thigh" pos="-0.2 -0.2 0">
          <joint name="hip_3" type="hinge" axis="0 0 1" range="-30 30"/>
          <geom name="back_left_thigh" type="capsule" size="0.08" fromto="0 0 0 -0.2 -0.2 0"/>
          <body name="back_left_shin" pos="-0.2 -0.2 0">
            <joint name="ankle_3" type="hinge" axis="-1 1 0" range="-70 -30"/>
            <geom name="back_left_shin" class="contact" type="capsule" size="0.08" fromto="0 0 0 -0.4 -0.4 0"/>
          </body>
        </body>
      </body>
      <body name="back_right_leg">
        <geom name="back_right_hip" type="capsule" size="0.08" fromto="0 0 0 0.2 -0.2 0"/>
        <body name="back_right_thigh" pos="0.2 -0.2 0">
          <joint name="hip_4" type="hinge" axis="0 0 1" range="-30 30"/>
          <geom name="back_right_thigh" type="capsule" size="0.08" fromto="0 0 0 0.2 -0.2 0"/>
          <body name="back_right_shin" pos="0.2 -0.2 0">
            <joint name="ankle_4" type="hinge" axis="1 1 0" range="30 70"/>
            <geom name="back_right_shin" class="contact" type="capsule" size="0.08" fromto="0 0 0 0.4 -0.4 0"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="hip_4" joint="hip_4"/>
    <motor name="ankle_4" joint="ankle_4"/>
    <motor name="hip_1" joint="hip_1"/>
    <motor name="ankle_1" joint="ankle_1"/>
    <motor name="hip_2" joint="hip_2"/>
    <motor name="ankle_2" joint="ankle_2"/>
    <motor name="hip_3" joint="hip_3"/>
    <motor name="ankle_3" joint="ankle_3"/>
  </actuator>
</mujoco>
