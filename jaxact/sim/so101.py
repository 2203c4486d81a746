"""The SO-101 pick-and-place scene, built in Python from primitives.

Kinematics, inertias, joint ranges and servo parameters are the SO-101's (TheRobotStudio SO-ARM100 "new
calibration" model as cleaned up in MuJoCo Menagerie's ``robotstudio_so101``; facts carried over, no file
copied). Every collision and visual geom is a primitive (box, sphere, capsule, plane) so that MJX-JAX stays fast
and the pure-JAX ray caster (``render.py``) can draw the scene.

Collision filtering (bitmasks, ``contype & conaffinity``): only the gripper pads touch the cube; the cube touches
the table and the bowl; the jaw tips touch the table. Arm self-collision, arm-bowl and everything visual are off.

Geom groups: 0 = visual (rendered, no collision), 1 = rendered and colliding (cube, bowl, table),
3 = collision only (gripper pads; not rendered). ``RENDER_GEOM_GROUPS`` names the rendered groups.

Joint names, ranges, the home pose and the one sim <-> LeRobot unit map (``radians_to_lerobot`` /
``lerobot_to_radians``: arm joints in degrees, zero at the middle of each range; gripper 0-100) live in
``jaxact.so101``, the SO-101 description shared with ``jaxact.hw``; they are re-exported here under the same names.
"""

from __future__ import annotations

import math

from jaxact.so101 import (  # noqa: F401  (re-exported: the one SO-101 description lives in jaxact.so101)
    ARM_JOINT_NAMES,
    GRIPPER_CLOSED_RAD,
    GRIPPER_OPEN_RAD,
    HOME_LEROBOT,
    HOME_QPOS_RAD,
    JOINT_LOWER_LEROBOT,
    JOINT_LOWER_RAD,
    JOINT_NAMES,
    JOINT_RANGES_RAD,
    JOINT_UPPER_LEROBOT,
    JOINT_UPPER_RAD,
    NUM_JOINTS,
    UNIT_OFFSET,
    UNIT_SCALE,
    check_lerobot_units,
    lerobot_to_radians,
    radians_to_lerobot,
)

# STS3215 position servo (P gain 16 as LeRobot writes it), joint friction/damping/armature.
SERVO_KP = 998.22  # N m / rad
SERVO_KV = 2.731  # N m s / rad
SERVO_FORCE_LIMIT = 2.94  # N m
# LeRobot writes Max_Torque_Limit=500 (50%) to the gripper servo at connect; the sim's gripper has the same cap.
GRIPPER_FORCE_LIMIT = 0.5 * SERVO_FORCE_LIMIT
JOINT_DAMPING = 0.60
JOINT_FRICTIONLOSS = 0.052
JOINT_ARMATURE = 0.028

TIMESTEP_S = 0.005

# Scene constants.
CUBE_HALF_SIZE_M = 0.0127  # a 2.54 cm cube
CUBE_MASS_KG = 0.01
TABLE_Z_M = 0.0
PAN_AXIS_XY_M = (0.0388353, 0.0)  # where the shoulder_pan axis meets the table
BOWL_WALLS = 12
BOWL_WALL_RADIUS_M = 0.0519
BOWL_WALL_Z_M = 0.0248
BOWL_WALL_HALF = (0.003, 0.015, 0.02)
BOWL_WALL_TILT_RAD = 0.35
BOWL_FLOOR_HALF = (0.04, 0.04, 0.003)
BOWL_INNER_RADIUS_M = 0.042  # inner radius at the bottom of the walls
BOWL_RIM_HEIGHT_M = 0.044
NUM_DISTRACTORS = 3
HIDDEN_Z_M = -0.5  # distractors live below the table (invisible) unless the condition places them

# Tool centre point in the gripper body frame: between the pads, about 2 cm from the fixed jaw (x = +0.012).
TCP_IN_GRIPPER_M = (0.012, 0.0, -0.088)

# Home / rest pose: HOME_QPOS_RAD (and HOME_LEROBOT), from jaxact.so101.

# Cameras.
TOP_CAMERA_POS_M = (0.18, 0.0, 0.55)
TOP_CAMERA_FOVY_DEG = 55.0
WRIST_CAMERA_FOVY_DEG = 48.46  # from the wrist camera's 3.6 mm focal length on a 5.76 x 3.24 mm sensor
CAMERA_NAMES = ("top", "wrist")

RENDER_GEOM_GROUPS = (0, 1)
COLLISION_ONLY_GROUP = 3

# Contact bitmasks.
_BIT_TABLE, _BIT_CUBE, _BIT_BOWL = 1, 2, 4

# MJX broad phase (the scene's ``max_geom_pairs`` custom numeric): of the 19 box-box candidate pairs (cube vs 6
# gripper pads and 13 bowl boxes) MJX runs the box-box narrow phase only on the 8 whose bounding spheres are
# closest. That is exact while at most 8 of them overlap; replays of the expert reach 6 (checked by
# tests/sim/test_env.py). C MuJoCo ignores the numeric and keeps its own broad phase.
MAX_GEOM_PAIRS = 8

# Constraint solver (Newton, pyramidal cone). MJX runs every line-search iteration under vmap (a fixed-length scan),
# so its length is paid on every solver iteration of every world. 8 line-search iterations follow the expert's
# 10/20 trajectories to < 4 mm (32 episodes, in distribution and position shift, all placed). The solver loop
# itself stops once every world has converged, so a lower cap buys nothing (10 -> 4: same speed on CPU) and 4
# lets the cube drift up to 46 mm under position shift (benchmarks/sim_fidelity.py); it stays at 10.
SOLVER_ITERATIONS = 10
SOLVER_LS_ITERATIONS = 8

# --------------------------------------------------------------------------------------------- kinematic chain
# (body, parent, pos in parent, quat (w, x, y, z) in parent, joint or None); every joint is a hinge about local z.
KINEMATIC_CHAIN = (
    ("shoulder", "base", (0.0388353, 0.0, 0.0624), (0.0, 0.0, -1.0, 0.0), "shoulder_pan"),
    ("upper_arm", "shoulder", (-0.0303992, -0.0182778, -0.0542), (0.5, -0.5, -0.5, -0.5), "shoulder_lift"),
    ("lower_arm", "upper_arm", (-0.11257, -0.028, 0.0), (0.70710678, 0.0, 0.0, 0.70710678), "elbow_flex"),
    ("wrist", "lower_arm", (-0.1349, 0.0052, 0.0), (0.70710678, 0.0, 0.0, -0.70710678), "wrist_flex"),
    ("gripper", "wrist", (0.0, -0.0611, 0.0181), (0.0172091, -0.0172091, 0.706897, 0.706897), "wrist_roll"),
    ("moving_jaw", "gripper", (0.0202, 0.0188, -0.0234), (0.70710678, 0.70710678, 0.0, 0.0), "gripper"),
)

# mass (kg), COM (m), fullinertia (Ixx Iyy Izz Ixy Ixz Iyz) per body.
INERTIALS = {
    "base": (0.147, (0.0137179, -5.19711e-05, 0.0334843),
             (1.14686e-4, 1.36117e-4, 1.30364e-4, -4.59787e-7, 4.97151e-6, 9.75275e-8)),
    "shoulder": (0.100006, (-0.0307604, -1.7e-05, -0.0252713),
                 (8.3759e-5, 8.10403e-5, 2.39783e-5, 7.55525e-8, -1.16342e-6, 1.54663e-7)),
    "upper_arm": (0.103, (-0.089847, -0.008382, 0.018409),
                  (4.08002e-5, 1.47318e-4, 1.42487e-4, -1.97819e-5, -4.03016e-8, 8.97326e-9)),
    "lower_arm": (0.104, (-0.098070, 0.0032438, 0.018283),
                  (2.87438e-5, 1.59844e-4, 1.4529e-4, 7.41152e-6, 1.26409e-6, -4.90188e-8)),
    "wrist": (0.079, (-0.000103312, -0.0386143, 0.0281156),
              (3.68263e-5, 2.5391e-5, 2.1e-5, 1.7893e-8, -5.28128e-8, 3.6412e-6)),
    "gripper": (0.087, (0.000214, 0.000245, -0.025187),
                (2.75087e-5, 4.33657e-5, 3.45059e-5, -3.35241e-7, -5.7352e-6, -5.17847e-8)),
    "moving_jaw": (0.012, (-0.001575, -0.0300244, 0.0192755),
                   (6.61427e-6, 1.89032e-6, 5.28738e-6, -3.19807e-7, -5.90717e-9, -1.09945e-7)),
}

_ARM_RGBA = "0.93 0.93 0.90 1"
_SERVO_RGBA = "0.12 0.12 0.13 1"
_PAD_CLASS = 'class="pad"'
_TIP_CLASS = 'class="tip"'


def _v(values) -> str:
    return " ".join(f"{float(x):.7g}" for x in values)


def _inertial(body: str) -> str:
    mass, com, inertia = INERTIALS[body]
    return f'<inertial pos="{_v(com)}" mass="{mass}" fullinertia="{_v(inertia)}"/>'


def _joint(name: str) -> str:
    lo, hi = JOINT_RANGES_RAD[name]
    return f'<joint name="{name}" class="servo" range="{lo} {hi}"/>'


def _quat_rz_ry(theta: float, tilt: float) -> tuple[float, float, float, float]:
    """Quaternion of Rz(theta) @ Ry(tilt)."""
    cz, sz = math.cos(theta / 2), math.sin(theta / 2)
    cy, sy = math.cos(tilt / 2), math.sin(tilt / 2)
    return (cz * cy, -sz * sy, cz * sy, sz * cy)


def _bowl_geoms() -> str:
    walls = []
    for i in range(BOWL_WALLS):
        theta = 2 * math.pi * i / BOWL_WALLS
        pos = (BOWL_WALL_RADIUS_M * math.cos(theta), BOWL_WALL_RADIUS_M * math.sin(theta), BOWL_WALL_Z_M)
        walls.append(f'<geom name="bowl_wall{i}" class="bowl" type="box" size="{_v(BOWL_WALL_HALF)}" '
                     f'pos="{_v(pos)}" quat="{_v(_quat_rz_ry(theta, BOWL_WALL_TILT_RAD))}"/>')
    walls.append(f'<geom name="bowl_floor" class="bowl" type="box" size="{_v(BOWL_FLOOR_HALF)}" '
                 f'pos="0 0 {BOWL_FLOOR_HALF[2]}"/>')
    return "\n        ".join(walls)


def _distractor_bodies() -> str:
    shapes = (
        ('type="box" size="0.018 0.012 0.012"', "0.15 0.35 0.85 1"),
        ('type="sphere" size="0.016"', "0.95 0.75 0.10 1"),
        ('type="capsule" size="0.01 0.02" euler="1.5708 0 0"', "0.20 0.70 0.30 1"),
    )
    bodies = []
    for i, (shape, rgba) in enumerate(shapes[:NUM_DISTRACTORS]):
        bodies.append(f'<body name="distractor{i}" pos="0.2 0 {HIDDEN_Z_M}">'
                      f'<geom name="distractor{i}" class="visual" {shape} pos="0 0 0.016" rgba="{rgba}"/></body>')
    return "\n    ".join(bodies)


def scene_xml() -> str:
    """The MJCF of the pick-and-place scene: SO-101, 2.54 cm cube, bowl (ring of boxes), table, cameras."""
    tcp = TCP_IN_GRIPPER_M
    top_x, top_y, top_z = TOP_CAMERA_POS_M
    home = " ".join(f"{q:.6g}" for q in HOME_QPOS_RAD)
    cube_z = TABLE_Z_M + CUBE_HALF_SIZE_M
    return f"""<mujoco model="so101_pick_place">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{TIMESTEP_S}" integrator="implicitfast" cone="pyramidal" iterations="{SOLVER_ITERATIONS}"
          ls_iterations="{SOLVER_LS_ITERATIONS}">
    <flag eulerdamp="disable"/>
  </option>
  <custom><numeric name="max_geom_pairs" data="{MAX_GEOM_PAIRS}"/></custom>
  <visual><headlight ambient="0.25 0.25 0.25" diffuse="0.2 0.2 0.2" specular="0 0 0"/></visual>
  <default>
    <default class="servo">
      <joint damping="{JOINT_DAMPING}" frictionloss="{JOINT_FRICTIONLOSS}" armature="{JOINT_ARMATURE}" axis="0 0 1"/>
      <position kp="{SERVO_KP}" kv="{SERVO_KV}" forcerange="{-SERVO_FORCE_LIMIT} {SERVO_FORCE_LIMIT}"/>
    </default>
    <default class="visual">
      <geom contype="0" conaffinity="0" group="0" mass="0" rgba="{_ARM_RGBA}"/>
    </default>
    <default class="servo_body">
      <geom contype="0" conaffinity="0" group="0" mass="0" type="box" rgba="{_SERVO_RGBA}"/>
    </default>
    <default class="pad">
      <geom contype="0" conaffinity="{_BIT_CUBE}" group="{COLLISION_ONLY_GROUP}" mass="0" condim="3"
            friction="1 0.005 0.0005" solref="0.01 1" priority="1" rgba="0.9 0.1 0.1 1"/>
    </default>
    <default class="tip">
      <geom contype="0" conaffinity="{_BIT_CUBE | _BIT_TABLE}" group="{COLLISION_ONLY_GROUP}" mass="0"
            condim="3" friction="1 0.005 0.0005" solref="0.01 1" priority="1" type="sphere" size="0.00075"
            rgba="0.9 0.1 0.1 1"/>
    </default>
    <default class="bowl">
      <geom contype="{_BIT_BOWL}" conaffinity="0" group="1" condim="3" rgba="0.85 0.55 0.25 1"/>
    </default>
  </default>

  <worldbody>
    <light name="top_light" pos="0.2 0 1.2" dir="0 0 -1" directional="true" diffuse="0.7 0.7 0.7"
           specular="0.1 0.1 0.1" ambient="0.1 0.1 0.1" castshadow="true"/>
    <geom name="table" type="plane" size="0.45 0.45 0.01" pos="0.2 0 {TABLE_Z_M}" contype="{_BIT_TABLE}"
          conaffinity="0" group="1" condim="3" rgba="0.55 0.47 0.38 1"/>
    <camera name="top" pos="{top_x} {top_y} {top_z}" xyaxes="0 -1 0 1 0 0" fovy="{TOP_CAMERA_FOVY_DEG}"/>

    <body name="base" pos="0 0 0">
      {_inertial("base")}
      <geom name="base_plate" class="visual" type="box" size="0.05 0.045 0.004" pos="0.03 0 0.004"/>
      <geom name="base_servo" class="servo_body" size="0.024 0.02 0.025" pos="0.0388 0 0.035"/>
      <geom name="base_shell" class="visual" type="box" size="0.03 0.03 0.012" pos="0.0388 0 0.048"/>
      <body name="shoulder" pos="{_v(KINEMATIC_CHAIN[0][2])}" quat="{_v(KINEMATIC_CHAIN[0][3])}">
        {_inertial("shoulder")}
        {_joint("shoulder_pan")}
        <geom name="shoulder_housing" class="visual" type="box" size="0.022 0.026 0.028" pos="-0.022 -0.008 -0.03"/>
        <geom name="shoulder_servo" class="servo_body" size="0.012 0.02 0.024" pos="-0.03 0.008 -0.054"/>
        <body name="upper_arm" pos="{_v(KINEMATIC_CHAIN[1][2])}" quat="{_v(KINEMATIC_CHAIN[1][3])}">
          {_inertial("upper_arm")}
          {_joint("shoulder_lift")}
          <geom name="upper_arm_link" class="visual" type="capsule" size="0.016"
                fromto="0 0 0.018 -0.11257 -0.028 0.018"/>
          <geom name="elbow_servo" class="servo_body" size="0.02 0.012 0.024" pos="-0.105 -0.02 0.018"/>
          <body name="lower_arm" pos="{_v(KINEMATIC_CHAIN[2][2])}" quat="{_v(KINEMATIC_CHAIN[2][3])}">
            {_inertial("lower_arm")}
            {_joint("elbow_flex")}
            <geom name="lower_arm_link" class="visual" type="capsule" size="0.014"
                  fromto="0 0 0.018 -0.1349 0.0052 0.018"/>
            <geom name="wrist_servo" class="servo_body" size="0.02 0.012 0.022" pos="-0.128 0.005 0.018"/>
            <body name="wrist" pos="{_v(KINEMATIC_CHAIN[3][2])}" quat="{_v(KINEMATIC_CHAIN[3][3])}">
              {_inertial("wrist")}
              {_joint("wrist_flex")}
              <geom name="wrist_link" class="visual" type="box" size="0.018 0.026 0.016" pos="0 -0.035 0.022"/>
              <body name="gripper" pos="{_v(KINEMATIC_CHAIN[4][2])}" quat="{_v(KINEMATIC_CHAIN[4][3])}">
                {_inertial("gripper")}
                {_joint("wrist_roll")}
                <site name="tcp" pos="{_v(tcp)}" size="0.003"/>
                <geom name="gripper_servo" class="servo_body" size="0.0325 0.015 0.015" pos="-0.0025 0 -0.022"/>
                <geom name="fixed_jaw_root" class="visual" type="box" size="0.01 0.015 0.005" pos="-0.024 0 -0.04"/>
                <geom name="fixed_jaw_finger" class="visual" type="box" size="0.0025 0.011 0.027"
                      pos="-0.0165 0 -0.072" euler="0 -0.1 0"/>
                <geom name="fixed_pad_tip" {_PAD_CLASS} type="capsule" size="0.0011 0.002" pos="-0.009 0 -0.103"
                      euler="1.57 0 0"/>
                <geom name="fixed_pad1" {_PAD_CLASS} type="box" size="0.001 0.004 0.004" pos="-0.009 0 -0.0982"/>
                <geom name="fixed_pad2" {_PAD_CLASS} type="box" size="0.001 0.005 0.006" pos="-0.0108 0 -0.0905"/>
                <geom name="fixed_pad3" {_PAD_CLASS} type="box" size="0.001 0.009 0.008" pos="-0.0125 0 -0.0727"/>
                <geom name="fixed_pad4" {_PAD_CLASS} type="box" size="0.001 0.01 0.008" pos="-0.0143 0 -0.053"/>
                <geom name="fixed_tip1" {_TIP_CLASS} pos="-0.0081 0 -0.101"/>
                <geom name="fixed_tip2" {_TIP_CLASS} pos="-0.0081 0.0035 -0.0975"/>
                <geom name="fixed_tip3" {_TIP_CLASS} pos="-0.0081 -0.0035 -0.0975"/>
                <body name="camera_mount">
                  <inertial pos="0 0.045 -0.035" mass="0.012" diaginertia="2e-6 2e-6 2e-6"/>
                  <geom name="camera_plate" class="servo_body" size="0.015 0.015 0.003" pos="-0.0025 0.03 -0.03"/>
                  <geom name="camera_board" class="servo_body" size="0.021 0.021 0.003" pos="-0.001 0.06 -0.04"
                        euler="-0.55 0 0"/>
                  <camera name="wrist" pos="0 0.055 -0.045" euler="-0.57 0 0" fovy="{WRIST_CAMERA_FOVY_DEG}"/>
                </body>
                <body name="moving_jaw" pos="{_v(KINEMATIC_CHAIN[5][2])}" quat="{_v(KINEMATIC_CHAIN[5][3])}">
                  {_inertial("moving_jaw")}
                  {_joint("gripper")}
                  <geom name="moving_jaw_root" class="visual" type="box" size="0.01 0.01 0.015" pos="0 -0.013 0.019"/>
                  <geom name="moving_jaw_finger" class="visual" type="box" size="0.0025 0.026 0.008"
                        pos="-0.0075 -0.05 0.0188" euler="0 0 0.1"/>
                  <geom name="moving_pad1" {_PAD_CLASS} type="box" size="0.001 0.004 0.004"
                        pos="-0.0113 -0.076 0.01875"/>
                  <geom name="moving_pad2" {_PAD_CLASS} type="box" size="0.001 0.005 0.006"
                        pos="-0.0093 -0.067 0.01875"/>
                  <geom name="moving_tip1" {_TIP_CLASS} pos="-0.012 -0.078 0.0192"/>
                  <geom name="moving_tip2" {_TIP_CLASS} pos="-0.012 -0.0745 0.0225"/>
                  <geom name="moving_tip3" {_TIP_CLASS} pos="-0.012 -0.0745 0.0155"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>

    <body name="cube" pos="0.2 0.1 {cube_z}">
      <freejoint name="cube_joint"/>
      <geom name="cube" type="box" size="{CUBE_HALF_SIZE_M} {CUBE_HALF_SIZE_M} {CUBE_HALF_SIZE_M}"
            mass="{CUBE_MASS_KG}" contype="{_BIT_CUBE}" conaffinity="{_BIT_TABLE | _BIT_BOWL}" group="1"
            condim="3" rgba="0.85 0.1 0.1 1"/>
    </body>
    <body name="bowl" pos="0.2 -0.1 {TABLE_Z_M}">
        {_bowl_geoms()}
    </body>
    {_distractor_bodies()}
  </worldbody>

  <actuator>
    {"".join(f'<position name="{n}" joint="{n}" class="servo" ctrlrange="{JOINT_RANGES_RAD[n][0]} '
             f'{JOINT_RANGES_RAD[n][1]}"' + (f' forcerange="{-GRIPPER_FORCE_LIMIT} {GRIPPER_FORCE_LIMIT}"'
                                              if n == "gripper" else "") + '/>' for n in JOINT_NAMES)}
  </actuator>

  <keyframe>
    <key name="home" qpos="{home} 0.2 0.1 {cube_z} 1 0 0 0" ctrl="{home}"/>
  </keyframe>
</mujoco>
"""


def load_model():
    """Compile the scene into a ``mujoco.MjModel``."""
    import mujoco

    return mujoco.MjModel.from_xml_string(scene_xml())
