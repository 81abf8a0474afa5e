<!-- A planar two-link arm in a vertical plane (written for smcjax's tests; MIT like smcjax).
     Links: 1 kg / 0.5 m and 0.8 kg / 0.4 m capsules, hinge axes along y, gravity along -z. -->
<mujoco model="two_link_arm">
  <compiler angle="radian"/>
  <option gravity="0 0 -9.81"/>
  <default>
    <joint type="hinge" axis="0 1 0" damping="0.05" armature="0.01"/>
    <geom type="capsule" size="0.03" contype="0" conaffinity="0"/>
  </default>
  <worldbody>
    <body name="upper_arm">
      <joint name="shoulder"/>
      <geom fromto="0 0 0 0.5 0 0" mass="1.0"/>
      <body name="forearm" pos="0.5 0 0">
        <joint name="elbow" range="-2.8 2.8" limited="true"/>
        <geom fromto="0 0 0 0.4 0 0" mass="0.8"/>
        <site name="hand" pos="0.4 0 0"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor joint="shoulder" gear="1"/>
    <motor joint="elbow" gear="1"/>
  </actuator>
  <keyframe>
    <key name="home" qpos="-0.3 1.2"/>
  </keyframe>
</mujoco>
