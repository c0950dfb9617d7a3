<!--
  Planar 3-link reaching arm of gymwire/Reacher3Link-v0 (guided cost learning, Finn et al. 2016).

  The arm moves in the horizontal plane z = 0: every hinge turns about +z, so gravity does no work
  on it and needs no compensation. Links are capsules of 0.1 m between joint centres; the
  fingertip site marks the end effector. Integration: timestep 0.005 s with frame_skip 10 in the
  env, so one control step lasts 0.05 s (20 Hz). The implicitfast integrator treats joint damping
  implicitly, which keeps the light distal link stable at this timestep.
-->
<mujoco model="reacher3link">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.005" integrator="implicitfast" gravity="0 0 -9.81"/>
  <visual>
    <global offwidth="480" offheight="480"/>
  </visual>

  <default>
    <!-- Damping caps the joint speeds at peak torque / damping (6, 4 and 2 rad/s), so the arm
         moves no more than a fraction of a radian per 0.05 s control step and settles within a
         few steps; armature regularises the small distal inertia. -->
    <joint type="hinge" axis="0 0 1" damping="0.05" armature="0.0005"/>
    <!-- The arm is planar and cannot collide with anything: no contacts at all. -->
    <geom contype="0" conaffinity="0" friction="1 0.005 0.0001"/>
    <motor ctrlrange="-1 1" ctrllimited="true"/>
  </default>

  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.92 0.92 0.92" rgb2="0.8 0.8 0.8"
             width="256" height="256"/>
    <material name="grid" texture="grid" texrepeat="8 8"/>
  </asset>

  <worldbody>
    <light name="top" pos="0 0 1.5" dir="0 0 -1" directional="true"/>
    <geom name="ground" type="plane" pos="0 0 -0.03" size="0.4 0.4 0.01" material="grid"/>
    <geom name="base" type="cylinder" pos="0 0 -0.01" size="0.02 0.02" rgba="0.3 0.3 0.3 1"/>

    <body name="link0" pos="0 0 0">
      <!-- Base joint: unlimited, the arm may turn all the way round. -->
      <joint name="joint0"/>
      <geom name="link0" type="capsule" fromto="0 0 0 0.1 0 0" size="0.01" mass="0.1"
            rgba="0.0 0.45 0.75 1"/>
      <body name="link1" pos="0.1 0 0">
        <joint name="joint1" range="-2.6 2.6"/>
        <geom name="link1" type="capsule" fromto="0 0 0 0.1 0 0" size="0.01" mass="0.1"
              rgba="0.0 0.55 0.85 1"/>
        <body name="link2" pos="0.1 0 0">
          <joint name="joint2" range="-2.6 2.6"/>
          <geom name="link2" type="capsule" fromto="0 0 0 0.1 0 0" size="0.01" mass="0.1"
                rgba="0.0 0.65 0.95 1"/>
          <site name="fingertip" pos="0.1 0 0" size="0.012" rgba="0.1 0.1 0.1 1"/>
        </body>
      </body>
    </body>

    <site name="target" pos="0.2 0.1 0" size="0.015" rgba="0.9 0.2 0.2 1"/>
  </worldbody>

  <actuator>
    <!-- gear = peak torque (N m) at |action| = 1. -->
    <motor name="joint0" joint="joint0" gear="0.3"/>
    <motor name="joint1" joint="joint1" gear="0.2"/>
    <motor name="joint2" joint="joint2" gear="0.1"/>
  </actuator>
</mujoco>
