<!-- Clearpath Jackal UGV for MJX: a box chassis on four sphere wheels, skid-steered by wheel
     velocity motors. Kept small for batched simulation: 4 sphere-plane contacts, no meshes.
     Dimensions are those of constants.py (which tests check against this file).
     The floor's friction is the terrain's: sim/env.py sets it per world (and per class under
     the robot); the wheels' friction is low so MuJoCo's max-combination picks the floor's. -->
<mujoco model="jackal">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.01" integrator="implicitfast" iterations="8" ls_iterations="8">
    <flag eulerdamp="disable"/>
  </option>

  <default>
    <geom contype="0" conaffinity="0" condim="3" friction="0.1 0.005 0.0001" solref="0.02 1"/>
    <default class="wheel">
      <geom type="sphere" size="0.098" mass="0.477" contype="1" conaffinity="0" rgba="0.1 0.1 0.1 1"/>
      <!-- armature: the motor's reflected inertia through its gearbox -->
      <joint type="hinge" axis="0 1 0" armature="0.02" damping="0.01"/>
      <velocity kv="30.0" ctrlrange="-20.408 20.408"/>
    </default>
  </default>

  <worldbody>
    <geom name="floor" type="plane" size="0 0 0.05" contype="1" conaffinity="1" friction="0.8 0.005 0.0001"
          rgba="0.5 0.5 0.5 1"/>
    <!-- base_link sits at wheel-axle height, z = wheel radius above the ground -->
    <body name="base_link" pos="0 0 0.098">
      <freejoint name="root"/>
      <!-- chassis: 15.092 kg = 17 kg less four 0.477 kg wheels, inertia of the 0.508 x 0.43 x 0.2 m box;
           centre of mass just above the axles (batteries sit low in the chassis) -->
      <inertial pos="0 0 0.02" mass="15.092" diaginertia="0.2829 0.3748 0.5570"/>
      <geom name="chassis_visual" type="box" size="0.254 0.168 0.1" pos="0 0 0.067" group="1" rgba="0.9 0.75 0.1 1"/>
      <!-- bumper: a sphere around the whole footprint (circumradius 0.334 m) that collides with the
           obstacle boxes only; sphere-box is cheap in MJX where box-box costs 5x the whole step -->
      <geom name="chassis" type="sphere" size="0.334" pos="0 0 0.067" contype="2" conaffinity="0" group="3"
            rgba="1 0 0 0.2"/>
      <body name="front_left_wheel_link" pos="0.131 0.188 0">
        <joint name="front_left_wheel" class="wheel"/>
        <geom name="front_left_wheel" class="wheel"/>
      </body>
      <body name="rear_left_wheel_link" pos="-0.131 0.188 0">
        <joint name="rear_left_wheel" class="wheel"/>
        <geom name="rear_left_wheel" class="wheel"/>
      </body>
      <body name="front_right_wheel_link" pos="0.131 -0.188 0">
        <joint name="front_right_wheel" class="wheel"/>
        <geom name="front_right_wheel" class="wheel"/>
      </body>
      <body name="rear_right_wheel_link" pos="-0.131 -0.188 0">
        <joint name="rear_right_wheel" class="wheel"/>
        <geom name="rear_right_wheel" class="wheel"/>
      </body>
    </body>
  </worldbody>

  <actuator>
    <velocity name="front_left_motor" joint="front_left_wheel" class="wheel"/>
    <velocity name="rear_left_motor" joint="rear_left_wheel" class="wheel"/>
    <velocity name="front_right_motor" joint="front_right_wheel" class="wheel"/>
    <velocity name="rear_right_motor" joint="rear_right_wheel" class="wheel"/>
  </actuator>
</mujoco>
