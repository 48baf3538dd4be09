"""Clearpath Jackal UGV: dimensions, mass and limits (SI units, REP 103 base frame).

Numbers follow Clearpath's published Jackal specification (chassis 508 x 430 x 250 mm, 17 kg,
2.0 m/s top speed) and its URDF (wheel radius 0.098 m, wheelbase 0.262 m, track 0.376 m).
The MJCF asset `jackal.xml` is written from these numbers; `tests/test_sim_physics.py` checks
that the compiled model agrees with them.
"""

from pathlib import Path

XML_PATH = Path(__file__).with_name("jackal.xml")

# --- body
CHASSIS_LENGTH_M = 0.508  # footprint along x (forward)
CHASSIS_WIDTH_M = 0.430  # footprint along y (left)
CHASSIS_HEIGHT_M = 0.250  # box from the axle plane up
TOTAL_MASS_KG = 17.0  # chassis + 4 wheels
WHEEL_MASS_KG = 0.477  # each
CHASSIS_MASS_KG = TOTAL_MASS_KG - 4 * WHEEL_MASS_KG

# --- wheels
WHEEL_RADIUS_M = 0.098
WHEEL_WIDTH_M = 0.040
WHEELBASE_M = 0.262  # front axle to rear axle
TRACK_M = 0.376  # left wheel centre to right wheel centre

# --- limits
MAX_SPEED_MPS = 2.0  # top speed of any wheel's contact point (and of the body)
MAX_WHEEL_RAD_S = MAX_SPEED_MPS / WHEEL_RADIUS_M  # actuator ctrlrange
MAX_YAW_RATE_RAD_S = 4.0  # commanded yaw rate limit (the real controller's default is ~4 rad/s)
# The motor controller ramps each wheel's speed at most this fast (like diff_drive_controller's
# acceleration limits): a step command then neither jolts the robot nor makes it hop.
MAX_WHEEL_ACCEL_MPS2 = 4.0
MAX_WHEEL_ACCEL_RAD_S2 = MAX_WHEEL_ACCEL_MPS2 / WHEEL_RADIUS_M

# Skid-steer: turning in place drags the wheels sideways, so the body turns slower than
# (v_r - v_l) / track. The kinematic model uses an effective track = TRACK_M * SLIP_FACTOR
# (the instantaneous-centre-of-rotation spread of Mandow et al. 2007). Calibrated on this model on
# REFERENCE_FRICTION ground: yaw rates within ~10 % for v in 0..1.5 m/s, omega in 0.3..1 rad/s
# (checked by `tests/test_sim_physics.py::test_commanded_arc`). Slippery ground turns more, grippy less.
SLIP_FACTOR = 2.3
REFERENCE_FRICTION = 0.8  # wheel-ground friction the slip factor was calibrated on (concrete)

# Radius of the disc that covers the footprint: obstacles are inflated by this for planning.
FOOTPRINT_RADIUS_M = 0.5 * (CHASSIS_LENGTH_M**2 + CHASSIS_WIDTH_M**2) ** 0.5

# Names in jackal.xml that code refers to.
BASE_BODY = "base_link"
FLOOR_GEOM = "floor"
CHASSIS_GEOM = "chassis"
WHEEL_JOINTS = ("front_left_wheel", "rear_left_wheel", "front_right_wheel", "rear_right_wheel")
LEFT_ACTUATORS = ("front_left_motor", "rear_left_motor")
RIGHT_ACTUATORS = ("front_right_motor", "rear_right_motor")
OBSTACLE_GEOM_PREFIX = "obstacle_"
