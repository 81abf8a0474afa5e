<!-- A 4-joint spatial arm (written for smcjax's compile-scaling test; MIT like smcjax):
     a turret (yaw about z), shoulder and elbow (pitch about y) and a wrist (pitch about y),
     capsule links, gravity along -z, joint damping and rotor inertia. -->
<mujoco model="arm4">
  <compiler angle="radian"/>
  <option gravity="0 0 -9.81"/>
  <default>
    <joint type="hinge" damping="0.1" armature="0.02"/>
    <geom type="capsule" size="0.03" contype="0" conaffinity="0"/>
  </default>
  <worldbody>
    <body name="turret" pos="0 0 0.1">
      <joint name="yaw" axis="0 0 1"/>
      <geom fromto="0 0 0 0 0 0.1" mass="2.0" size="0.05"/>
      <body name="upper_arm" pos="0 0 0.1">
        <joint name="shoulder" axis="0 1 0"/>
        <geom fromto="0 0 0 0.4 0 0" mass="1.2"/>
        <body name="forearm" pos="0.4 0 0">
          <joint name="elbow" axis="0 1 0"/>
          <geom fromto="0 0 0 0.3 0 0" mass="0.8"/>
          <body name="hand" pos="0.3 0 0">
            <joint name="wrist" axis="0 1 0"/>
            <geom fromto="0 0 0 0.1 0 0" mass="0.3"/>
            <site name="tip" pos="0.1 0 0"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor joint="yaw"/>
    <motor joint="shoulder"/>
    <motor joint="elbow"/>
    <motor joint="wrist"/>
  </actuator>
</mujoco>
