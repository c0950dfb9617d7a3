<!--
  PR2-like 7-DOF arm inserting a peg into a hole: gymwire/PegInsertion-v0 (guided cost learning,
  Finn et al. 2016). Primitives only, no meshes.

  Kinematics follow the PR2's right arm: shoulder pan (z), shoulder lift (y), upper-arm roll (x),
  elbow flex (y), forearm roll (x), wrist flex (y), wrist roll (x), with a 0.1 m shoulder offset,
  a 0.4 m upper arm and a 0.321 m forearm. At zero angles the arm points along +x; positive lift,
  elbow and wrist flex turn the next link downwards (towards -z). The peg (a capsule of radius
  0.01 m spanning 0.12 m) is welded to the wrist-roll link, its axis along that link's x axis.

  The hole body sits on the table; its origin is the centre of the hole's bottom. Its four walls
  and floor leave a 0.04 × 0.04 m opening, 0.1 m deep. The env moves the body (model.body_pos) at
  every reset. Only the peg and the gripper collide, and only with the hole and the table:
  contype/conaffinity bits make arm links pass through everything (as the paper's arm never
  touches anything else) while the peg must enter through the opening.

  Gravity is compensated the way a robot driver would: gravcomp="1" on every moving body makes
  MuJoCo apply the exact gravity torques as passive forces, so actions only accelerate the arm.
  Integration: timestep 0.005 s, frame_skip 10 in the env, so one control step is 0.05 s (20 Hz).
  implicitfast integrates the joint damping implicitly.
-->
<mujoco model="peg_insertion">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.005" integrator="implicitfast" gravity="0 0 -9.81"/>
  <visual>
    <global offwidth="480" offheight="480"/>
  </visual>

  <default>
    <!-- Arm links: visual and inertial only, never in contact. -->
    <geom contype="0" conaffinity="0" rgba="0.75 0.75 0.78 1"/>
    <joint type="hinge" limited="true"/>
    <motor ctrlrange="-1 1" ctrllimited="true"/>
    <default class="contact">
      <!-- Peg and gripper: contype 1 hits the hole and the table (conaffinity 1), and nothing in
           the arm (whose conaffinity is 0). -->
      <geom contype="1" conaffinity="0" friction="0.5 0.005 0.0001" solref="0.01 1"/>
    </default>
    <default class="obstacle">
      <geom contype="0" conaffinity="1" friction="0.5 0.005 0.0001" solref="0.01 1"
            rgba="0.55 0.35 0.2 1"/>
    </default>
  </default>

  <asset>
    <texture name="floor" type="2d" builtin="checker" rgb1="0.85 0.85 0.85" rgb2="0.7 0.7 0.7"
             width="256" height="256"/>
    <material name="floor" texture="floor" texrepeat="6 6"/>
  </asset>

  <worldbody>
    <light name="key" pos="0.5 -0.8 1.6" dir="-0.2 0.5 -1" directional="true"/>
    <light name="fill" pos="0.2 0.8 1.2" dir="0 -0.5 -1" directional="true" diffuse="0.3 0.3 0.3"/>
    <geom name="floor" type="plane" pos="0 0 -0.6" size="1.5 1.5 0.01" material="floor"/>
    <!-- Table: top surface at z = 0. -->
    <geom name="table" class="obstacle" type="box" pos="0.6 0 -0.02" size="0.3 0.45 0.02"
          rgba="0.6 0.5 0.4 1"/>
    <geom name="table_leg" type="box" pos="0.6 0 -0.31" size="0.05 0.05 0.27"
          rgba="0.45 0.38 0.3 1"/>
    <!-- Torso the arm hangs on, visual only. -->
    <geom name="torso" type="box" pos="-0.1 0 -0.05" size="0.08 0.14 0.5" rgba="0.35 0.35 0.4 1"/>

    <body name="shoulder_pan_link" pos="0 0 0.55" gravcomp="1">
      <joint name="shoulder_pan" axis="0 0 1" range="-1.7 1.7" damping="3" armature="0.2"/>
      <geom name="shoulder_pan" type="capsule" fromto="0 0 -0.1 0 0 0.1" size="0.07" mass="5"/>
      <body name="shoulder_lift_link" pos="0.1 0 0" gravcomp="1">
        <joint name="shoulder_lift" axis="0 1 0" range="-0.52 1.39" damping="3" armature="0.2"/>
        <geom name="shoulder_lift" type="sphere" size="0.07" mass="2"/>
        <body name="upper_arm_roll_link" pos="0 0 0" gravcomp="1">
          <joint name="upper_arm_roll" axis="1 0 0" range="-2.2 2.2" damping="1.5" armature="0.1"/>
          <geom name="upper_arm" type="capsule" fromto="0.05 0 0 0.35 0 0" size="0.05" mass="3"/>
          <body name="elbow_flex_link" pos="0.4 0 0" gravcomp="1">
            <joint name="elbow_flex" axis="0 1 0" range="-0.2 2.32" damping="1.5" armature="0.1"/>
            <geom name="elbow" type="sphere" size="0.055" mass="1"/>
            <body name="forearm_roll_link" pos="0 0 0" gravcomp="1">
              <joint name="forearm_roll" axis="1 0 0" limited="false" damping="0.3" armature="0.02"/>
              <geom name="forearm" type="capsule" fromto="0.05 0 0 0.28 0 0" size="0.04" mass="1.5"/>
              <body name="wrist_flex_link" pos="0.321 0 0" gravcomp="1">
                <joint name="wrist_flex" axis="0 1 0" range="-1.0 2.18" damping="0.3" armature="0.02"/>
                <geom name="wrist" type="sphere" size="0.035" mass="0.3"/>
                <body name="wrist_roll_link" pos="0 0 0" gravcomp="1">
                  <joint name="wrist_roll" axis="1 0 0" limited="false" damping="0.1" armature="0.01"/>
                  <geom name="gripper" class="contact" type="capsule" fromto="0.02 0 0 0.065 0 0"
                        size="0.025" mass="0.4" rgba="0.3 0.3 0.35 1"/>
                  <geom name="finger_l" type="box" pos="0.095 0.018 0" size="0.012 0.005 0.012"
                        mass="0.02" rgba="0.3 0.3 0.35 1"/>
                  <geom name="finger_r" type="box" pos="0.095 -0.018 0" size="0.012 0.005 0.012"
                        mass="0.02" rgba="0.3 0.3 0.35 1"/>
                  <!-- The peg: a body without joints, so it is welded to the wrist-roll link. It
                       spans x = 0.09 .. 0.21 of the wrist frame (0.12 m with its round ends);
                       peg_tip is its end, peg_top the point 0.1 m back along its axis. -->
                  <body name="peg" pos="0.09 0 0" gravcomp="1">
                    <geom name="peg" class="contact" type="capsule" fromto="0.01 0 0 0.11 0 0"
                          size="0.01" mass="0.1" rgba="0.85 0.7 0.1 1"/>
                    <site name="peg_tip" pos="0.12 0 0" size="0.006" rgba="1 0 0 1"/>
                    <site name="peg_top" pos="0.02 0 0" size="0.006" rgba="0 0 1 1"/>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>

    <!-- Hole: origin at the centre of its bottom (the floor's top face); the env sets its x/y.
         Inner half-width 0.02 m, walls 0.02 m thick and 0.1 m high, floor 0.02 m thick, so the
         body's z of 0.02 puts the floor on the table. -->
    <body name="hole" pos="0.6 0 0.02">
      <geom name="hole_floor" class="obstacle" type="box" pos="0 0 -0.01" size="0.04 0.04 0.01"/>
      <geom name="wall_px" class="obstacle" type="box" pos="0.03 0 0.05" size="0.01 0.04 0.05"/>
      <geom name="wall_nx" class="obstacle" type="box" pos="-0.03 0 0.05" size="0.01 0.04 0.05"/>
      <geom name="wall_py" class="obstacle" type="box" pos="0 0.03 0.05" size="0.02 0.01 0.05"/>
      <geom name="wall_ny" class="obstacle" type="box" pos="0 -0.03 0.05" size="0.02 0.01 0.05"/>
      <site name="hole_bottom" pos="0 0 0" size="0.006" rgba="1 0 0 0.6"/>
      <site name="hole_top" pos="0 0 0.1" size="0.006" rgba="0 0 1 0.6"/>
    </body>
  </worldbody>

  <actuator>
    <!-- gear = peak torque (N m) at |action| = 1, a third to a half of the PR2's effort limits:
         with gravity compensated, torque only has to accelerate the arm. -->
    <motor name="shoulder_pan" joint="shoulder_pan" gear="15"/>
    <motor name="shoulder_lift" joint="shoulder_lift" gear="15"/>
    <motor name="upper_arm_roll" joint="upper_arm_roll" gear="8"/>
    <motor name="elbow_flex" joint="elbow_flex" gear="8"/>
    <motor name="forearm_roll" joint="forearm_roll" gear="1.5"/>
    <motor name="wrist_flex" joint="wrist_flex" gear="1.5"/>
    <motor name="wrist_roll" joint="wrist_roll" gear="0.5"/>
  </actuator>
</mujoco>
