<!-- Car: a four-wheeled MuJoCo car for the paper's kinematic-car scenario (section 5).

     The chassis rides on a free joint; its body frame sits at the rear-axle midpoint
     (site "rear_axle", the reference point of the kinematic model). Two front wheels
     steer about vertical kingpins through the wheel centres (position servos
     "steer_left"/"steer_right"; the task writes Ackermann angles for the commanded
     bicycle angle phi), and spin freely. The two rear wheels are driven through an
     open differential: a fixed tendon "rear_diff" = mean of the two spin angles, with
     one velocity servo "drive" on it, so both wheels get the same torque and their
     *mean* speed follows the target u / r while they may differ in a turn.

     Tyres: the contact geoms are spheres (one clean contact point straight below the
     kingpin, so lateral tyre forces put no torque on the steering); condim 3 gives
     Coulomb friction in both tangential directions (longitudinal and lateral), so the
     car can slip and drift: its motion only approximates the kinematic model.
     The cylinders are visual rims (no collision, no mass). The chassis box does not
     collide. All sizes, masses, gains and friction below are rewritten from the task
     file by mjadapt.scenarios.car.build_model; the numbers here are the deployment
     defaults (wheelbase 2.1 m, track 1.5 m, wheel radius 0.3 m, speed 5.1 m/s). -->
<mujoco model="car">
  <compiler angle="radian" autolimits="true"/>
  <!-- implicitfast: the servo damping is integrated implicitly. Warm start is off so
       that a step depends only on (qpos, qvel, ctrl): a restored snapshot then
       reproduces a step bit for bit (Newton converges in a few iterations anyway). -->
  <option timestep="0.002" gravity="0 0 -9.81" integrator="implicitfast" cone="elliptic"
          solver="Newton" iterations="50" tolerance="1e-10">
    <flag warmstart="disable"/>
  </option>
  <visual>
    <global offwidth="1280" offheight="720"/>
  </visual>
  <default>
    <geom contype="0" conaffinity="0" friction="1.0 0.005 0.0001" rgba="0.2 0.4 0.8 1"/>
    <default class="tyre">
      <geom type="sphere" size="0.3" contype="1" conaffinity="0" condim="3" mass="20"
            friction="1.0 0.005 0.0001" group="3" rgba="0.1 0.1 0.1 1"/>
    </default>
    <default class="rim">
      <geom type="cylinder" size="0.3 0.1" euler="1.5707963267948966 0 0" mass="0"
            contype="0" conaffinity="0" group="1" rgba="0.15 0.15 0.15 1"/>
    </default>
    <default class="spin">
      <joint type="hinge" axis="0 1 0" damping="0" frictionloss="0" armature="0"/>
    </default>
    <default class="steer">
      <joint type="hinge" axis="0 0 1" damping="0" frictionloss="0" armature="0.01"/>
    </default>
  </default>

  <worldbody>
    <light name="sun" pos="0 0 30" dir="0 0 -1" directional="true"/>
    <geom name="ground" type="plane" size="0 0 1" contype="0" conaffinity="1" condim="3"
          friction="1.0 0.005 0.0001" rgba="0.45 0.45 0.45 1"/>
    <body name="chassis" pos="0 0 0.3">
      <freejoint name="root"/>
      <site name="rear_axle" pos="0 0 0" size="0.05" rgba="1 0 0 1"/>
      <geom name="body" type="box" pos="1.05 0 0.3" size="1.85 0.7 0.25" mass="1200"/>

      <body name="rear_left" pos="0 0.75 0">
        <joint name="rear_left_spin" class="spin"/>
        <geom name="rear_left_tyre" class="tyre"/>
        <geom name="rear_left_rim" class="rim"/>
      </body>
      <body name="rear_right" pos="0 -0.75 0">
        <joint name="rear_right_spin" class="spin"/>
        <geom name="rear_right_tyre" class="tyre"/>
        <geom name="rear_right_rim" class="rim"/>
      </body>

      <body name="front_left_knuckle" pos="2.1 0.75 0">
        <joint name="steer_left" class="steer"/>
        <inertial pos="0 0 0" mass="2" diaginertia="0.01 0.01 0.01"/>
        <body name="front_left">
          <joint name="front_left_spin" class="spin"/>
          <geom name="front_left_tyre" class="tyre"/>
          <geom name="front_left_rim" class="rim"/>
        </body>
      </body>
      <body name="front_right_knuckle" pos="2.1 -0.75 0">
        <joint name="steer_right" class="steer"/>
        <inertial pos="0 0 0" mass="2" diaginertia="0.01 0.01 0.01"/>
        <body name="front_right">
          <joint name="front_right_spin" class="spin"/>
          <geom name="front_right_tyre" class="tyre"/>
          <geom name="front_right_rim" class="rim"/>
        </body>
      </body>
    </body>
  </worldbody>

  <tendon>
    <!-- open differential: the servo acts on the mean spin angle, equal torque per wheel -->
    <fixed name="rear_diff">
      <joint joint="rear_left_spin" coef="0.5"/>
      <joint joint="rear_right_spin" coef="0.5"/>
    </fixed>
  </tendon>

  <actuator>
    <position name="steer_left" joint="steer_left" kp="2000" dampratio="1" ctrlrange="-0.9 0.9"/>
    <position name="steer_right" joint="steer_right" kp="2000" dampratio="1" ctrlrange="-0.9 0.9"/>
    <velocity name="drive" tendon="rear_diff" kv="1000"/>
  </actuator>
</mujoco>
