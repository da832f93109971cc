<!-- A parallel two-finger gripper shaped like a Robotiq 2F-85 (85 mm stroke), built from
     primitives. Frame: origin on the tool flange (UR tool0), z = approach direction,
     fingers close along x. One motor on the left finger; the right finger mirrors it
     through an equality constraint (the real linkage couples them). The controller in
     reconvla_ur5/twin/controller.py closes the force/position loop on the motor.
     Fingers 55 mm from the palm to the tips, pads on the last 34 mm. Site "tcp": the centre
     between the fingertips (the default TCP), 0.145 m from the flange. -->
<mujoco model="gripper_2f85">
  <default>
    <default class="gripper">
      <geom contype="2" conaffinity="3" group="2" rgba="0.15 0.15 0.16 1" friction="1.0 0.01 0.001"/>
      <default class="pad">
        <geom friction="1.5 0.02 0.002" condim="4" solref="0.004 1" solimp="0.95 0.99 0.001" rgba="0.05 0.05 0.05 1"/>
      </default>
    </default>
  </default>
  <worldbody>
    <body name="gripper_base" childclass="gripper" gravcomp="1">
      <inertial pos="0 0 0.05" mass="0.9" diaginertia="0.0015 0.0015 0.0008"/>
      <geom name="coupling" type="cylinder" size="0.0375 0.0055" pos="0 0 0.0055" rgba="0.25 0.25 0.27 1"/>
      <geom name="housing" type="box" size="0.036 0.034 0.031" pos="0 0 0.042"/>
      <geom name="palm" type="box" size="0.050 0.014 0.008" pos="0 0 0.081" rgba="0.3 0.3 0.32 1"/>
      <body name="finger_left" pos="0 0 0.090" gravcomp="1">
        <joint name="finger_left" type="slide" axis="1 0 0" range="0 0.0425" damping="2" armature="0.01"/>
        <inertial pos="0.008 0 0.030" mass="0.05" diaginertia="1e-5 1e-5 1e-5"/>
        <geom name="finger_left_link" type="box" size="0.006 0.011 0.0275" pos="0.012 0 0.0275"/>
        <geom name="finger_left_pad" class="pad" type="box" size="0.003 0.010 0.017" pos="0.003 0 0.038"/>
      </body>
      <body name="finger_right" pos="0 0 0.090" gravcomp="1">
        <joint name="finger_right" type="slide" axis="-1 0 0" range="0 0.0425" damping="2" armature="0.01"/>
        <inertial pos="-0.008 0 0.030" mass="0.05" diaginertia="1e-5 1e-5 1e-5"/>
        <geom name="finger_right_link" type="box" size="0.006 0.011 0.0275" pos="-0.012 0 0.0275"/>
        <geom name="finger_right_pad" class="pad" type="box" size="0.003 0.010 0.017" pos="-0.003 0 0.038"/>
      </body>
      <site name="tcp" pos="0 0 0.145" size="0.004" rgba="1 0 0 1" group="5"/>
    </body>
  </worldbody>
  <equality>
    <joint name="finger_coupling" joint1="finger_right" joint2="finger_left" polycoef="0 1 0 0 0"
           solref="0.005 1"/>
  </equality>
  <actuator>
    <motor name="finger" joint="finger_left" ctrlrange="-240 240"/>
  </actuator>
</mujoco>
