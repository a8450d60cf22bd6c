<!-- Unitree A1-class quadruped, written for loco_warp from public specifications
     (link lengths 0.2 m, hip offsets 0.183/0.047 m, masses and inertias from the published
     A1 description). Primitive collision shapes only: box trunk, cylinder hips, capsule
     thighs/calves, sphere feet. Actuators are added by loco_warp (joint position drives). -->
<mujoco model="a1">
  <compiler angle="radian"/>
  <worldbody>
    <body name="trunk" pos="0 0 0.34">
      <freejoint name="root"/>
      <inertial pos="0.0127 0.0022 0.0005" mass="4.713" diaginertia="0.016840 0.056579 0.064714"/>
      <geom name="trunk_geom" type="box" size="0.1335 0.097 0.057"/>
    <body name="FR_hip" pos="0.1830 -0.0470 0">
      <inertial pos="-0.003311 -0.000635 0.000031" mass="0.696" diaginertia="0.000469 0.000807 0.000553"/>
      <joint name="FR_hip_joint" type="hinge" axis="1 0 0" range="-0.802851 0.802851"/>
      <geom name="FR_hip_geom" type="cylinder" size="0.046 0.02" quat="0.707107 0.707107 0 0"/>
      <body name="FR_thigh" pos="0 -0.08505 0">
        <inertial pos="-0.003237 0.022327 -0.027326" mass="1.013" diaginertia="0.005529 0.005139 0.001368"/>
        <joint name="FR_thigh_joint" type="hinge" axis="0 1 0" range="-1.0472 4.18879"/>
        <geom name="FR_thigh_geom" type="capsule" size="0.0245" fromto="0 0 -0.03 0 0 -0.17"/>
        <body name="FR_calf" pos="0 0 -0.2">
          <inertial pos="0.004727 0 -0.131975" mass="0.226" diaginertia="0.003014 0.003014 0.000032"/>
          <joint name="FR_calf_joint" type="hinge" axis="0 1 0" range="-2.69653 -0.916298"/>
          <geom name="FR_calf_geom" type="capsule" size="0.013" fromto="0 0 -0.02 0 0 -0.17"/>
          <geom name="FR_foot" type="sphere" size="0.02" pos="0 0 -0.2"/>
        </body>
      </body>
    </body>
    <body name="FL_hip" pos="0.1830 0.0470 0">
      <inertial pos="-0.003311 0.000635 0.000031" mass="0.696" diaginertia="0.000469 0.000807 0.000553"/>
      <joint name="FL_hip_joint" type="hinge" axis="1 0 0" range="-0.802851 0.802851"/>
      <geom name="FL_hip_geom" type="cylinder" size="0.046 0.02" quat="0.707107 0.707107 0 0"/>
      <body name="FL_thigh" pos="0 0.08505 0">
        <inertial pos="-0.003237 -0.022327 -0.027326" mass="1.013" diaginertia="0.005529 0.005139 0.001368"/>
        <joint name="FL_thigh_joint" type="hinge" axis="0 1 0" range="-1.0472 4.18879"/>
        <geom name="FL_thigh_geom" type="capsule" size="0.0245" fromto="0 0 -0.03 0 0 -0.17"/>
        <body name="FL_calf" pos="0 0 -0.2">
          <inertial pos="0.004727 0 -0.131975" mass="0.226" diaginertia="0.003014 0.003014 0.000032"/>
          <joint name="FL_calf_joint" type="hinge" axis="0 1 0" range="-2.69653 -0.916298"/>
          <geom name="FL_calf_geom" type="capsule" size="0.013" fromto="0 0 -0.02 0 0 -0.17"/>
          <geom name="FL_foot" type="sphere" size="0.02" pos="0 0 -0.2"/>
        </body>
      </body>
    </body>
    <body name="RR_hip" pos="-0.1830 -0.0470 0">
      <inertial pos="0.003311 -0.000635 0.000031" mass="0.696" diaginertia="0.000469 0.000807 0.000553"/>
      <joint name="RR_hip_joint" type="hinge" axis="1 0 0" range="-0.802851 0.802851"/>
      <geom name="RR_hip_geom" type="cylinder" size="0.046 0.02" quat="0.707107 0.707107 0 0"/>
      <body name="RR_thigh" pos="0 -0.08505 0">
        <inertial pos="-0.003237 0.022327 -0.027326" mass="1.013" diaginertia="0.005529 0.005139 0.001368"/>
        <joint name="RR_thigh_joint" type="hinge" axis="0 1 0" range="-1.0472 4.18879"/>
        <geom name="RR_thigh_geom" type="capsule" size="0.0245" fromto="0 0 -0.03 0 0 -0.17"/>
        <body name="RR_calf" pos="0 0 -0.2">
          <inertial pos="0.004727 0 -0.131975" mass="0.226" diaginertia="0.003014 0.003014 0.000032"/>
          <joint name="RR_calf_joint" type="hinge" axis="0 1 0" range="-2.69653 -0.916298"/>
          <geom name="RR_calf_geom" type="capsule" size="0.013" fromto="0 0 -0.02 0 0 -0.17"/>
          <geom name="RR_foot" type="sphere" size="0.02" pos="0 0 -0.2"/>
        </body>
      </body>
    </body>
    <body name="RL_hip" pos="-0.1830 0.0470 0">
      <inertial pos="0.003311 0.000635 0.000031" mass="0.696" diaginertia="0.000469 0.000807 0.000553"/>
      <joint name="RL_hip_joint" type="hinge" axis="1 0 0" range="-0.802851 0.802851"/>
      <geom name="RL_hip_geom" type="cylinder" size="0.046 0.02" quat="0.707107 0.707107 0 0"/>
      <body name="RL_thigh" pos="0 0.08505 0">
        <inertial pos="-0.003237 -0.022327 -0.027326" mass="1.013" diaginertia="0.005529 0.005139 0.001368"/>
        <joint name="RL_thigh_joint" type="hinge" axis="0 1 0" range="-1.0472 4.18879"/>
        <geom name="RL_thigh_geom" type="capsule" size="0.0245" fromto="0 0 -0.03 0 0 -0.17"/>
        <body name="RL_calf" pos="0 0 -0.2">
          <inertial pos="0.004727 0 -0.131975" mass="0.226" diaginertia="0.003014 0.003014 0.000032"/>
          <joint name="RL_calf_joint" type="hinge" axis="0 1 0" range="-2.69653 -0.916298"/>
          <geom name="RL_calf_geom" type="capsule" size="0.013" fromto="0 0 -0.02 0 0 -0.17"/>
          <geom name="RL_foot" type="sphere" size="0.02" pos="0 0 -0.2"/>
        </body>
      </body>
    </body>
    </body>
  </worldbody>
</mujoco>
