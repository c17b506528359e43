<!-- cf2x.xml plus the fly-through-gate obstacle of the authors' FlyThruGateAviary: an 0.8 x 0.05 x 0.05 m
     architrave at (0, -1, 0.55) on two pillars of ten 0.05 m cubes at x = +-0.3, y = -1 (z 0.02 + 0.05 k).
     Static geoms here (the original's cubes are dynamic bodies; a drone that touches them has failed
     either way). -->
<mujoco model="cf2x_gate">
  <include file="cf2x.xml"/>
  <worldbody>
    <geom name="architrave" type="box" pos="0 -1 0.55" size="0.4 0.025 0.025" contype="2" conaffinity="2" rgba="0.6 0.3 0.1 1"/>
    <geom name="pillar_left" type="box" pos="-0.3 -1 0.245" size="0.025 0.025 0.25" contype="2" conaffinity="2" rgba="0.6 0.3 0.1 1"/>
    <geom name="pillar_right" type="box" pos="0.3 -1 0.245" size="0.025 0.025 0.25" contype="2" conaffinity="2" rgba="0.6 0.3 0.1 1"/>
  </worldbody>
</mujoco>
