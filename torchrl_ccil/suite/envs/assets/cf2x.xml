<!-- Crazyflie 2.x ("cf2x") for torchrl_ccil's drone tasks: the constants of gym-pybullet-drones'
     cf2x.urdf (../shared/docs/domains-drone-racing.md A.1). Rotor thrust kf*rpm^2, the yaw torque and
     Bullet's default base damping are applied from Python (torchrl_ccil/envs/drone.py) through
     xfrc_applied, because MuJoCo actuators are linear in ctrl. The drone does not collide with the
     ground (contype/conaffinity 2 vs the floor's 1), as in the authors' fork; the gate (cf2x_gate.xml)
     is in the drone's collision group. -->
<mujoco model="cf2x">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.004166666666666667" gravity="0 0 -9.8" integrator="Euler"/>
  <worldbody>
    <geom name="floor" type="plane" size="5 5 0.05" contype="1" conaffinity="1" rgba="0.8 0.8 0.8 1"/>
    <body name="drone" pos="0 0 0.1125">
      <freejoint name="drone"/>
      <inertial pos="0 0 0" mass="0.027" diaginertia="1.4e-5 1.4e-5 2.17e-5"/>
      <geom name="hull" type="cylinder" size="0.06 0.0125" contype="2" conaffinity="2" mass="0" rgba="0.2 0.2 0.8 1"/>
      <site name="prop0" pos="0.028 0.028 0" size="0.005"/>
      <site name="prop1" pos="-0.028 0.028 0" size="0.005"/>
      <site name="prop2" pos="-0.028 -0.028 0" size="0.005"/>
      <site name="prop3" pos="0.028 -0.028 0" size="0.005"/>
      <!-- a touch sensor's volume around the hull: a drone-gate contact shows in sensordata -->
      <site name="hull_touch" type="cylinder" size="0.065 0.02" rgba="0 0 0 0"/>
    </body>
  </worldbody>
  <sensor>
    <touch name="hull_touch" site="hull_touch"/>
  </sensor>
</mujoco>
