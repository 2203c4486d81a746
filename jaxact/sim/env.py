"""The SO-101 pick-and-place environment in MJX: pure ``reset(rng)`` and ``step(state, action)`` over pytrees.

One world per call; batch with ``jax.vmap`` and loop with ``lax.scan``::

    env = PickPlaceEnv(EnvConfig(condition="lighting"))
    state = jax.vmap(env.reset)(jax.random.split(key, 8))
    state = jax.vmap(env.step)(state, action)           # action: (8, 6) in LeRobot units

Observations use the dataset's keys and units: ``observation.state`` (6,) float32 in LeRobot units (degrees for
the arm, 0-100 for the gripper), ``observation.images.top`` / ``observation.images.wrist`` uint8 (H, W, 3) when
``render`` is on. Keys starting with ``privileged.`` hold simulator truth for scripted policies only
(``privileged.cube_pos`` (3,), ``privileged.cube_quat`` (4,), ``privileged.bowl_pos`` (3,) in metres, and
``privileged.episode_seed``, a uint32 drawn at reset); ``jaxact.sim.evaluate`` strips them for learned policies.

The action is the goal position of the six servos in LeRobot units (as ``action`` in the dataset); it is held
for ``substeps`` physics steps of 5 ms (10 Hz control: 20 substeps). Non-finite action entries hold the previous
goal.

Physics (``EnvConfig.physics``): ``"mjx"`` steps MJX's JAX backend inside the jitted program (GPU, TPU);
``"mujoco"`` steps C MuJoCo on the host through ``jax.pure_callback`` (the same model, integrator and solver
settings; on a CPU it steps far faster than MJX there and compiles in seconds); ``"auto"`` (the default) picks
``"mujoco"`` on a CPU backend and ``"mjx"`` elsewhere, once, when the env is built (``resolve_physics``). Every
other part of the env (reset draws, model fields, observations, rendering, success flags) is the same JAX code
for both. C MuJoCo and MJX differ in their broad phase and solver details, so trajectories agree closely, not
exactly; every result records the physics it ran on.

Conditions are per-world changes of model fields (``body_pos``, ``cam_pos``/``cam_quat``, ``light_*``,
``geom_rgba``) drawn at reset and kept in ``EnvState.model_fields``, so a vmapped ``step`` runs every world on its
own model. Success signals are latched flags (see ``success_signals``).
"""

from __future__ import annotations

import dataclasses
import math
import types
import warnings
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from jaxact.sim._mjx import mjx

from jaxact.features import CAMERA_TOP, CAMERA_WRIST, OBS_STATE
from jaxact.sim import so101
from jaxact.sim.mujoco_physics import HostPhysics, MujocoData, resolve_physics

CONDITIONS = ("in_distribution", "position_shift", "lighting", "distractors", "camera_shift")
PHYSICS = ("auto", "mjx", "mujoco")
PRIVILEGED_PREFIX = "privileged."
CUBE_POS = PRIVILEGED_PREFIX + "cube_pos"
CUBE_QUAT = PRIVILEGED_PREFIX + "cube_quat"
BOWL_POS = PRIVILEGED_PREFIX + "bowl_pos"
EPISODE_SEED = PRIVILEGED_PREFIX + "episode_seed"

# Training ("in distribution") ranges, polar about the shoulder_pan axis: radius (m), azimuth (rad, +y side).
CUBE_RADIUS_M = (0.16, 0.24)
CUBE_AZIMUTH_RAD = (0.25, 0.75)
CUBE_YAW_RAD = (-math.pi / 4, math.pi / 4)
BOWL_RADIUS_M = (0.17, 0.23)
BOWL_AZIMUTH_RAD = (-0.75, -0.25)
# position_shift bands: (radius range, azimuth range), one chosen uniformly; all lie outside the training ranges.
CUBE_SHIFT_BANDS = (((0.12, 0.155), (0.25, 0.95)), ((0.245, 0.26), (0.25, 0.95)), ((0.12, 0.26), (0.80, 0.95)))
BOWL_SHIFT_BANDS = (((0.13, 0.165), (-0.95, -0.25)), ((0.235, 0.25), (-0.95, -0.25)),
                    ((0.13, 0.25), (-0.95, -0.80)))

# Success thresholds.
LIFT_HEIGHT_M = 0.03  # cube bottom this far above the table ...
HOLD_DISTANCE_M = 0.04  # ... with its centre this close to the tool centre point = picked
IN_BOWL_RADIUS_M = 0.045  # cube centre within this xy distance of the bowl centre ...
IN_BOWL_HEIGHT_M = 0.04  # ... and below this height = inside the bowl
HOME_TOLERANCE_DEG = 10.0  # every arm joint within this of the home pose = returned home

Range = tuple[float, float]


@dataclasses.dataclass(frozen=True)
class LightingRanges:
    """Per-episode draws of the scene light, each uniform: ``tilt_deg`` from straight down (towards an azimuth
    uniform over the circle), diffuse ``intensity`` times a per-channel ``tint``, and the light's ``ambient``
    (the headlight's 0.25 ambient is added in the renderer). The scene's fixed light: straight down, diffuse
    0.7, ambient 0.1."""

    tilt_deg: Range = (0.0, 50.0)
    intensity: Range = (0.3, 1.0)
    tint: Range = (0.8, 1.2)
    ambient: Range = (0.1, 0.45)

    def __post_init__(self):
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if len(value) != 2 or not 0 <= value[0] <= value[1]:
                raise ValueError(f"LightingRanges.{field.name}: expected a range (lo, hi) with 0 <= lo <= hi, "
                                 f"got {value}")
        if self.tilt_deg[1] >= 90.0:
            raise ValueError(f"LightingRanges.tilt_deg: the light must come from above (< 90), got {self.tilt_deg}")


# The ``lighting`` condition's light (a shift from the fixed light, and wider than STUDY_LIGHTING).
LIGHTING_SHIFT = LightingRanges()
# The study's varied room light, drawn in distribution by EnvConfig.study().
STUDY_LIGHTING = LightingRanges(tilt_deg=(0.0, 30.0), intensity=(0.55, 0.85), tint=(0.92, 1.08),
                                ambient=(0.05, 0.2))


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Static environment settings (hashable; one compiled env per config).

    control_hz: policy rate; substeps = round(1 / (control_hz * 0.005 s)) physics steps per action.
    episode_steps: control steps of one episode (evaluation horizon, collected episode length).
    top_size_hw, wrist_size_hw: image size (height, width) of each camera.
    render: False gives a physics-only env (no image keys); shadows: hard shadows of the scene light.
    condition: one of CONDITIONS.
    physics: ``"auto"``, ``"mjx"`` or ``"mujoco"`` (see the module docstring; ``resolve_physics``).
    lighting: the light's per-episode variation in distribution (``LightingRanges``; None: the scene's fixed
    light). It holds under every condition but ``lighting``, which draws from ``LIGHTING_SHIFT`` instead.

    Presets: ``EnvConfig()`` (short scripted episodes, 96x128 cameras) and ``EnvConfig.study()``.
    """

    control_hz: float = 10.0
    episode_steps: int = 80
    top_size_hw: tuple[int, int] = (96, 128)
    wrist_size_hw: tuple[int, int] = (96, 128)
    render: bool = True
    shadows: bool = True
    condition: str = "in_distribution"
    lighting: LightingRanges | None = None
    physics: str = "auto"

    @staticmethod
    def study() -> EnvConfig:
        """The study's setting: 50 s episodes, room for the teleoperation-paced demonstrations of
        ``ExpertConfig.teleop()`` (~34 s, at most ~48 s), both cameras at 240x320 (the 2.54 cm cube spans about
        11 x 11 pixels of the top camera; the study recorded 480x640) and the light varied per episode
        (``STUDY_LIGHTING``); cube and bowl positions as in distribution."""
        return EnvConfig(episode_steps=500, top_size_hw=(240, 320), wrist_size_hw=(240, 320),
                         lighting=STUDY_LIGHTING)

    def __post_init__(self):
        if self.condition not in CONDITIONS:
            raise ValueError(f"EnvConfig.condition: expected one of {CONDITIONS}, got {self.condition!r}")
        if self.physics not in PHYSICS:
            raise ValueError(f"EnvConfig.physics: expected one of {PHYSICS}, got {self.physics!r}")
        if not self.control_hz > 0:
            raise ValueError(f"EnvConfig.control_hz: expected a positive rate, got {self.control_hz}")
        substeps = 1.0 / (self.control_hz * so101.TIMESTEP_S)
        if abs(substeps - round(substeps)) > 1e-6 or round(substeps) < 1:
            raise ValueError(f"EnvConfig.control_hz: 1/control_hz must be a whole number of "
                             f"{so101.TIMESTEP_S} s physics steps, got {self.control_hz} Hz")
        if self.episode_steps < 1:
            raise ValueError(f"EnvConfig.episode_steps: expected >= 1, got {self.episode_steps}")
        for name in ("top_size_hw", "wrist_size_hw"):
            size = getattr(self, name)
            if len(size) != 2 or min(size) < 1:
                raise ValueError(f"EnvConfig.{name}: expected (height, width) >= 1, got {size}")

    @property
    def substeps(self) -> int:
        return int(round(1.0 / (self.control_hz * so101.TIMESTEP_S)))

    @property
    def image_sizes(self) -> dict[str, tuple[int, int]]:
        """{camera name: (height, width)} of the rendered cameras (empty without rendering)."""
        return {"top": tuple(self.top_size_hw), "wrist": tuple(self.wrist_size_hw)} if self.render else {}


@struct.dataclass
class EnvState:
    """One world. ``model_fields``: this world's randomised model fields (name -> array)."""

    data: mjx.Data | MujocoData  # mjx.Data with physics "mjx", MujocoData with "mujoco"
    obs: dict[str, jax.Array]
    picked: jax.Array  # bool (), latched
    placed: jax.Array  # bool (), latched
    returned_home: jax.Array  # bool (), latched
    step_count: jax.Array  # int32 ()
    rng: jax.Array
    model_fields: dict[str, jax.Array]


def _polar_to_xy(radius, azimuth):
    return jnp.stack([so101.PAN_AXIS_XY_M[0] + radius * jnp.cos(azimuth),
                      so101.PAN_AXIS_XY_M[1] + radius * jnp.sin(azimuth)])


def _uniform(key, lo_hi):
    return jax.random.uniform(key, (), minval=lo_hi[0], maxval=lo_hi[1])


def _sample_xy(key, radius, azimuth):
    k_r, k_a = jax.random.split(key)
    return _polar_to_xy(_uniform(k_r, radius), _uniform(k_a, azimuth))


def _sample_xy_bands(key, bands):
    k_band, k_r, k_a = jax.random.split(key, 3)
    radius = jnp.array([b[0] for b in bands])
    azimuth = jnp.array([b[1] for b in bands])
    band = jax.random.randint(k_band, (), 0, len(bands))
    return _polar_to_xy(_uniform(k_r, radius[band]), _uniform(k_a, azimuth[band]))


def _axis_angle_quat(axis, angle):
    axis = axis / jnp.linalg.norm(axis)
    return jnp.concatenate([jnp.cos(angle / 2)[None], jnp.sin(angle / 2) * axis])


def _quat_mul(a, b):
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return jnp.stack([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                      w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


class PickPlaceEnv:
    """SO-101 picks the cube and drops it into the bowl, then returns home. ``reset``/``step`` are pure.

    ``physics``: the engine ``config.physics`` resolved to (``"mjx"`` or ``"mujoco"``) when the env was built.
    """

    def __init__(self, config: EnvConfig = EnvConfig()):
        self.config = config
        self.physics = resolve_physics(config.physics)
        self.mj_model = so101.load_model()
        self.mjx_model = mjx.put_model(self.mj_model, impl="jax")
        self._engine = HostPhysics(self.mj_model) if self.physics == "mujoco" else _MjxPhysics(self)
        if self.physics == "mujoco" and jax.default_backend() != "cpu":
            warnings.warn(f"EnvConfig(physics='mujoco') on the {jax.default_backend()} backend steps C MuJoCo on "
                          "the host: every control step copies the worlds' state from the device and back; "
                          "physics='auto' or 'mjx' keeps it on the device", stacklevel=2)
        m = self.mj_model
        name = lambda obj, n: mujoco.mj_name2id(m, obj, n)  # noqa: E731
        self.cube_body = name(mujoco.mjtObj.mjOBJ_BODY, "cube")
        self.bowl_body = name(mujoco.mjtObj.mjOBJ_BODY, "bowl")
        self.distractor_bodies = np.array([name(mujoco.mjtObj.mjOBJ_BODY, f"distractor{i}")
                                           for i in range(so101.NUM_DISTRACTORS)])
        self.distractor_geoms = np.array([name(mujoco.mjtObj.mjOBJ_GEOM, f"distractor{i}")
                                          for i in range(so101.NUM_DISTRACTORS)])
        self.tcp_site = name(mujoco.mjtObj.mjOBJ_SITE, "tcp")
        self.camera_ids = {c: name(mujoco.mjtObj.mjOBJ_CAMERA, c) for c in so101.CAMERA_NAMES}
        self.cube_qpos_adr = int(m.jnt_qposadr[name(mujoco.mjtObj.mjOBJ_JOINT, "cube_joint")])
        self.arm_qpos_adr = np.array([m.jnt_qposadr[name(mujoco.mjtObj.mjOBJ_JOINT, j)] for j in so101.JOINT_NAMES])
        self.arm_dof_adr = np.array([m.jnt_dofadr[name(mujoco.mjtObj.mjOBJ_JOINT, j)] for j in so101.JOINT_NAMES])
        self._default_fields = {
            "body_pos": jnp.asarray(m.body_pos, jnp.float32),
            "cam_pos": jnp.asarray(m.cam_pos, jnp.float32),
            "cam_quat": jnp.asarray(m.cam_quat, jnp.float32),
            "light_dir": jnp.asarray(m.light_dir, jnp.float32),
            "light_diffuse": jnp.asarray(m.light_diffuse, jnp.float32),
            "light_ambient": jnp.asarray(m.light_ambient, jnp.float32),
            "geom_rgba": jnp.asarray(m.geom_rgba, jnp.float32),
        }
        self._render_scene = None
        if config.render:
            from jaxact.sim import render  # the pure-JAX ray caster (helper module)

            self._render = render
            self._render_scene = render.RenderScene.from_model(self.mj_model, groups=so101.RENDER_GEOM_GROUPS)

    # ------------------------------------------------------------------------------------------ properties
    @property
    def action_size(self) -> int:
        return so101.NUM_JOINTS

    @property
    def dt_s(self) -> float:
        return 1.0 / self.config.control_hz

    # ------------------------------------------------------------------------------------ randomisation
    def sample_model_fields(self, rng: jax.Array, cube_xy: jax.Array) -> tuple[dict[str, jax.Array], jax.Array]:
        """This world's model fields for the config's condition; returns (fields, bowl_xy)."""
        cond = self.config.condition
        k_bowl, k_light, k_dis, k_cam = jax.random.split(rng, 4)
        fields = dict(self._default_fields)
        if cond == "position_shift":
            bowl_xy = _sample_xy_bands(k_bowl, BOWL_SHIFT_BANDS)
        else:
            bowl_xy = _sample_xy(k_bowl, BOWL_RADIUS_M, BOWL_AZIMUTH_RAD)
        body_pos = fields["body_pos"].at[self.bowl_body, :2].set(bowl_xy)
        lighting = LIGHTING_SHIFT if cond == "lighting" else self.config.lighting
        if lighting is not None:
            fields.update(self._vary_light(k_light, fields, lighting))
        if cond == "distractors":
            body_pos, rgba = self._place_distractors(k_dis, body_pos, fields["geom_rgba"], cube_xy, bowl_xy)
            fields["geom_rgba"] = rgba
        if cond == "camera_shift":
            fields["cam_pos"], fields["cam_quat"] = self._shift_cameras(k_cam)
        fields["body_pos"] = body_pos
        return fields, bowl_xy

    @staticmethod
    def _vary_light(rng, fields, ranges: LightingRanges) -> dict[str, jax.Array]:
        k_tilt, k_az, k_int, k_tint, k_amb = jax.random.split(rng, 5)
        tilt = jax.random.uniform(k_tilt, (), minval=math.radians(ranges.tilt_deg[0]),
                                  maxval=math.radians(ranges.tilt_deg[1]))
        az = jax.random.uniform(k_az, (), minval=-math.pi, maxval=math.pi)
        direction = jnp.stack([jnp.sin(tilt) * jnp.cos(az), jnp.sin(tilt) * jnp.sin(az), -jnp.cos(tilt)])
        intensity = jax.random.uniform(k_int, (), minval=ranges.intensity[0], maxval=ranges.intensity[1])
        tint = jax.random.uniform(k_tint, (3,), minval=ranges.tint[0], maxval=ranges.tint[1])
        ambient = jax.random.uniform(k_amb, (), minval=ranges.ambient[0], maxval=ranges.ambient[1])
        return {"light_dir": fields["light_dir"].at[0].set(direction),
                "light_diffuse": fields["light_diffuse"].at[0].set(jnp.clip(intensity * tint, 0.0, 1.0)),
                "light_ambient": fields["light_ambient"].at[0].set(jnp.full((3,), ambient))}

    def _place_distractors(self, rng, body_pos, rgba, cube_xy, bowl_xy):
        candidates = 8
        for i, (body, geom) in enumerate(zip(self.distractor_bodies, self.distractor_geoms)):
            k_pos, k_rgb, rng = jax.random.split(rng, 3)
            k_r, k_a = jax.random.split(k_pos)
            xy = _polar_to_xy(jax.random.uniform(k_r, (candidates,), minval=0.10, maxval=0.28),
                              jax.random.uniform(k_a, (candidates,), minval=-1.0, maxval=1.0)).T  # (C, 2)
            ok = (jnp.linalg.norm(xy - cube_xy, axis=-1) > 0.07) & (jnp.linalg.norm(xy - bowl_xy, axis=-1) > 0.10)
            for j in range(i):  # keep apart from the distractors already placed
                ok &= jnp.linalg.norm(xy - body_pos[self.distractor_bodies[j], :2], axis=-1) > 0.05
            first = jnp.argmax(ok)
            pos = jnp.where(ok[first], jnp.concatenate([xy[first], jnp.zeros(1)]),
                            body_pos[body])  # no free spot: stays hidden under the table
            body_pos = body_pos.at[body].set(pos)
            rgba = rgba.at[geom, :3].set(jax.random.uniform(k_rgb, (3,), minval=0.1, maxval=0.95))
        return body_pos, rgba

    def _shift_cameras(self, rng):
        cam_pos, cam_quat = self._default_fields["cam_pos"], self._default_fields["cam_quat"]
        shifts = {"top": (0.04, math.radians(8.0)), "wrist": (0.005, math.radians(5.0))}
        for cam, (max_shift_m, max_angle_rad) in shifts.items():
            k_pos, k_axis, k_angle, rng = jax.random.split(rng, 4)
            cid = self.camera_ids[cam]
            cam_pos = cam_pos.at[cid].add(jax.random.uniform(k_pos, (3,), minval=-max_shift_m, maxval=max_shift_m))
            axis = jax.random.normal(k_axis, (3,))
            angle = jax.random.uniform(k_angle, (), minval=0.0, maxval=max_angle_rad)
            cam_quat = cam_quat.at[cid].set(_quat_mul(_axis_angle_quat(axis, angle), cam_quat[cid]))
        return cam_pos, cam_quat

    # -------------------------------------------------------------------------------------------- core
    def model_for(self, model_fields: dict[str, jax.Array]) -> mjx.Model:
        """The MJX model of one world (the static model with this world's fields swapped in)."""
        return self.mjx_model.replace(**model_fields)

    def sample_scene(self, rng: jax.Array) -> tuple[jax.Array, dict[str, jax.Array]]:
        """The condition's random draw for one episode: cube pose (7,) (xyz, quat wxyz) and the model fields."""
        k_cube, k_yaw, k_fields = jax.random.split(rng, 3)
        if self.config.condition == "position_shift":
            cube_xy = _sample_xy_bands(k_cube, CUBE_SHIFT_BANDS)
        else:
            cube_xy = _sample_xy(k_cube, CUBE_RADIUS_M, CUBE_AZIMUTH_RAD)
        yaw = _uniform(k_yaw, CUBE_YAW_RAD)
        fields, _ = self.sample_model_fields(k_fields, cube_xy)
        cube_pose = jnp.concatenate([cube_xy, jnp.array([so101.TABLE_Z_M + so101.CUBE_HALF_SIZE_M]),
                                     jnp.stack([jnp.cos(yaw / 2), 0.0, 0.0, jnp.sin(yaw / 2)])])
        return cube_pose, fields

    def initial_qpos(self, cube_pose: jax.Array) -> jax.Array:
        """An episode's first qpos (nq,): the arm at home, the cube at ``cube_pose`` (7,) (xyz, quat wxyz)."""
        qpos = jnp.asarray(self.mj_model.qpos0, jnp.float32)
        qpos = qpos.at[self.arm_qpos_adr].set(jnp.asarray(so101.HOME_QPOS_RAD))
        return qpos.at[self.cube_qpos_adr:self.cube_qpos_adr + 7].set(cube_pose)

    def reset(self, rng: jax.Array) -> EnvState:
        """A new episode: arm at home, cube and bowl placed by the condition. Pure; vmap over ``rng``."""
        k_scene, k_seed, k_next = jax.random.split(rng, 3)
        cube_pose, fields = self.sample_scene(k_scene)
        qpos = self.initial_qpos(cube_pose)
        data = self._engine.initial_data(fields, qpos, jnp.asarray(so101.HOME_QPOS_RAD, jnp.float32))
        seed = jax.random.bits(k_seed, (), jnp.uint32)
        obs = self._observe(data, fields, seed)
        false = jnp.zeros((), bool)
        return EnvState(data=data, obs=obs, picked=false, placed=false, returned_home=false,
                        step_count=jnp.zeros((), jnp.int32), rng=k_next, model_fields=fields)

    def step(self, state: EnvState, action: jax.Array) -> EnvState:
        """Apply one action (6,) in LeRobot units for ``substeps`` physics steps; update obs and flags."""
        goal_rad = so101.lerobot_to_radians(jnp.asarray(action, jnp.float32))
        ctrl = jnp.where(jnp.isfinite(goal_rad), goal_rad, state.data.ctrl)
        ctrl = jnp.clip(ctrl, so101.JOINT_LOWER_RAD, so101.JOINT_UPPER_RAD)
        data = self._engine.advance(state.model_fields, state.data.replace(ctrl=ctrl), self.config.substeps)
        obs = self._observe(data, state.model_fields, state.obs[EPISODE_SEED])
        lifted, in_bowl, at_home = self.success_signals(data, obs[BOWL_POS])
        picked = state.picked | lifted
        placed = state.placed | (picked & in_bowl)
        returned_home = state.returned_home | (placed & in_bowl & at_home)
        return state.replace(data=data, obs=obs, picked=picked, placed=placed, returned_home=returned_home,
                             step_count=state.step_count + 1)

    def success_signals(self, data: mjx.Data | MujocoData,
                        bowl_pos: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        """Instantaneous (lifted, in_bowl, at_home) booleans of one world.

        lifted: the cube's bottom is >= LIFT_HEIGHT_M above the table and its centre within HOLD_DISTANCE_M of
        the tool centre point (held, not knocked). in_bowl: cube centre within IN_BOWL_RADIUS_M (xy) of the bowl
        centre and below IN_BOWL_HEIGHT_M. at_home: all five arm joints within HOME_TOLERANCE_DEG of home.
        """
        cube = data.xpos[self.cube_body]
        tcp = data.site_xpos[self.tcp_site]
        lifted = ((cube[2] - so101.CUBE_HALF_SIZE_M - so101.TABLE_Z_M >= LIFT_HEIGHT_M)
                  & (jnp.linalg.norm(cube - tcp) <= HOLD_DISTANCE_M))
        in_bowl = (jnp.linalg.norm(cube[:2] - bowl_pos[:2]) <= IN_BOWL_RADIUS_M) & (cube[2] <= IN_BOWL_HEIGHT_M)
        arm_deg = so101.radians_to_lerobot(data.qpos[self.arm_qpos_adr])[:5]
        at_home = jnp.all(jnp.abs(arm_deg - so101.HOME_LEROBOT[:5]) <= HOME_TOLERANCE_DEG)
        return lifted, in_bowl, at_home

    def replay_in_mujoco(self, actions, qpos, body_pos) -> dict[str, np.ndarray]:
        """Replay a batch's actions in C MuJoCo (host side, one thread): a fast CPU check of open-loop actions.

        actions: (T, B, 6) in LeRobot units; qpos: (B, nq) each world's first qpos (``state.data.qpos`` after
        ``reset``, or ``initial_qpos``); body_pos: (B, nbody, 3) its ``model_fields["body_pos"]`` (the bowl; the
        other randomised fields are visual). Same control period as ``step``, flags latched as there. Returns
        ``picked`` / ``placed`` / ``returned_home`` (T, B) bool and ``cube_pos`` (T, B, 3). C MuJoCo's broad
        phase and solver are not MJX's, so trajectories agree closely, not exactly; MJX (``step``) is the
        reference.
        """
        actions = np.asarray(actions, np.float64)
        qpos0, body_pos = np.asarray(qpos, np.float64), np.asarray(body_pos, np.float64)
        if actions.ndim != 3 or actions.shape[1:] != (qpos0.shape[0], so101.NUM_JOINTS):
            raise ValueError(f"replay_in_mujoco: expected actions (T, {qpos0.shape[0]}, {so101.NUM_JOINTS}), got "
                             f"{actions.shape}")
        m = so101.load_model()
        d = mujoco.MjData(m)
        signals = jax.jit(lambda xpos, site_xpos, qpos, bowl: self.success_signals(
            types.SimpleNamespace(xpos=xpos, site_xpos=site_xpos, qpos=qpos), bowl))
        flags = np.zeros((3, *actions.shape[:2]), bool)
        cube_pos = np.zeros((*actions.shape[:2], 3))
        for w in range(actions.shape[1]):
            m.body_pos[:] = body_pos[w]
            mujoco.mj_resetData(m, d)
            d.qpos[:] = qpos0[w]
            d.ctrl[:] = qpos0[w, self.arm_qpos_adr]
            picked = placed = home = False
            for t, goal_rad in enumerate(so101.lerobot_to_radians(actions[:, w])):
                goal_rad = np.where(np.isfinite(goal_rad), goal_rad, d.ctrl)  # as step: hold the previous goal
                d.ctrl[:] = np.clip(goal_rad, so101.JOINT_LOWER_RAD, so101.JOINT_UPPER_RAD)
                for _ in range(self.config.substeps):
                    mujoco.mj_step(m, d)
                mujoco.mj_kinematics(m, d)
                lifted, in_bowl, at_home = (bool(x) for x in signals(d.xpos, d.site_xpos, d.qpos,
                                                                     body_pos[w, self.bowl_body]))
                picked |= lifted
                placed |= picked and in_bowl
                home |= placed and in_bowl and at_home
                flags[:, t, w] = picked, placed, home
                cube_pos[t, w] = d.xpos[self.cube_body]
        return {"picked": flags[0], "placed": flags[1], "returned_home": flags[2], "cube_pos": cube_pos}

    def _observe(self, data: mjx.Data | MujocoData, fields: dict[str, jax.Array], seed: jax.Array):
        q_rad = data.qpos[self.arm_qpos_adr]
        obs = {
            OBS_STATE: so101.radians_to_lerobot(q_rad).astype(jnp.float32),
            CUBE_POS: data.xpos[self.cube_body],
            CUBE_QUAT: data.xquat[self.cube_body],
            BOWL_POS: data.xpos[self.bowl_body],
            EPISODE_SEED: seed,
        }
        if self.config.render:
            obs.update(self.render_images(data, fields))
        return obs

    def render_images(self, data: mjx.Data | MujocoData, fields: dict[str, jax.Array]) -> dict[str, jax.Array]:
        """Both cameras of one world, uint8 (H, W, 3) under their dataset keys."""
        light = self._render.Light.from_model(self.mj_model, light_dir=fields["light_dir"],
                                              light_diffuse=fields["light_diffuse"],
                                              light_ambient=fields["light_ambient"])
        images = {}
        for key, cam, (height, width) in ((CAMERA_TOP, "top", self.config.top_size_hw),
                                          (CAMERA_WRIST, "wrist", self.config.wrist_size_hw)):
            cid = self.camera_ids[cam]
            images[key] = self._render.render_camera(
                self._render_scene, data.geom_xpos, data.geom_xmat, data.cam_xpos[cid], data.cam_xmat[cid],
                fovy_deg=float(self.mj_model.cam_fovy[cid]), height=height, width=width, light=light,
                geom_rgba=fields["geom_rgba"], shadows=self.config.shadows)
        return images


class _MjxPhysics:
    """MJX's JAX backend behind the same two calls as ``HostPhysics``: one world's data from its model fields."""

    def __init__(self, env: PickPlaceEnv):
        self._env = env

    def initial_data(self, model_fields, qpos, ctrl) -> mjx.Data:
        m = self._env.model_for(model_fields)
        return mjx.forward(m, mjx.make_data(m).replace(qpos=qpos, ctrl=ctrl))

    def advance(self, model_fields, data: mjx.Data, num_steps: int) -> mjx.Data:
        m = self._env.model_for(model_fields)
        data, _ = jax.lax.scan(lambda d, _: (mjx.step(m, d), None), data, None, length=num_steps)
        # Positions of bodies, geoms and cameras for the new qpos (mjx.step leaves them one substep behind).
        return mjx.camlight(m, mjx.kinematics(m, data))


def policy_observation(obs: dict[str, Any]) -> dict[str, Any]:
    """The observation a learned policy sees: every key except the privileged simulator truth."""
    return {k: v for k, v in obs.items() if not k.startswith(PRIVILEGED_PREFIX)}
