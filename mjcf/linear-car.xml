<!-- Linear car: a cart on a frictionless rail. The actuator's activation is the
     acceleration: a first-order lag (dyntype="filter", time constant = dynprm)
     of the commanded acceleration, applied as force = mass * activation.
     Variants change the lag (dynprm) and the gain (mass) from the task file. -->
<mujoco model="linear-car">
  <option timestep="0.001" gravity="0 0 -9.81" integrator="Euler"/>
  <default>
    <geom contype="0" conaffinity="0"/>
  </default>
  <worldbody>
    <light pos="0 0 10"/>
    <geom name="rail" type="box" size="100 0.05 0.01" pos="50 0 0" rgba="0.5 0.5 0.5 1"/>
    <body name="car" pos="0 0 0.3">
      <joint name="slide" type="slide" axis="1 0 0" damping="0" frictionloss="0"/>
      <geom name="chassis" type="box" size="1.0 0.5 0.25" mass="1000" rgba="0.2 0.4 0.8 1"/>
    </body>
  </worldbody>
  <actuator>
    <general name="throttle" joint="slide" dyntype="filter" dynprm="0.4" gaintype="fixed"
             gainprm="1000" biastype="none" ctrllimited="true" ctrlrange="-3 3"/>
  </actuator>
</mujoco>
