<!-- Adaptive cruise control: a lead car and an ego car on one straight road.
     Each car is a point mass on its own frictionless slide joint along x (its
     qpos is its absolute position); the cars never touch (contype 0), a
     collision is read from the gap x_lead - x_ego <= 0. Each car's actuator
     is a first-order lag (dyntype="filter", time constant = dynprm) of the
     commanded acceleration; its activation is the acceleration and the force
     is mass * activation (gainprm = mass = the body's inertial mass).
     The task writes the lead's command (the 0.6 sin(0.2 t) profile) and the
     ego's command (the action) every control step. Variants change the lags,
     the masses and the gains from the task file via dm_control.mjcf.
     Visuals: the lead's body extends ahead of its reference point, the ego's
     behind, so the drawn bumper-to-bumper gap equals d_rel. -->
<mujoco model="cruise">
  <option timestep="0.001" gravity="0 0 -9.81" integrator="Euler"/>
  <default>
    <geom contype="0" conaffinity="0"/>
    <joint type="slide" axis="1 0 0" damping="0" frictionloss="0" armature="0" limited="false"/>
  </default>
  <visual>
    <map zfar="10000"/>
  </visual>
  <worldbody>
    <light pos="0 0 50" dir="0 0 -1" directional="true"/>
    <geom name="road" type="box" size="4000 4 0.05" pos="3950 0 -0.05" rgba="0.3 0.3 0.3 1"/>
    <body name="lead" pos="0 0 0.75">
      <joint name="lead_slide"/>
      <inertial pos="0 0 0" mass="1500" diaginertia="500 2000 2000"/>
      <geom name="lead_body" type="box" size="2.2 0.9 0.6" pos="2.2 0 0" rgba="0.85 0.25 0.2 1"/>
    </body>
    <body name="ego" pos="0 0 0.75">
      <joint name="ego_slide"/>
      <inertial pos="0 0 0" mass="1500" diaginertia="500 2000 2000"/>
      <geom name="ego_body" type="box" size="2.2 0.9 0.6" pos="-2.2 0 0" rgba="0.2 0.4 0.85 1"/>
    </body>
  </worldbody>
  <actuator>
    <general name="lead_throttle" joint="lead_slide" dyntype="filter" dynprm="0.5" gaintype="fixed"
             gainprm="1500" biastype="none" ctrllimited="true" ctrlrange="-10 10"/>
    <general name="ego_throttle" joint="ego_slide" dyntype="filter" dynprm="0.5" gaintype="fixed"
             gainprm="1500" biastype="none" ctrllimited="true" ctrlrange="-3 2"/>
  </actuator>
</mujoco>
