"""A scripted pick-and-place expert for the SO-101 scene: IK waypoints with noise, run as a pure policy.

As in ACT's scripted sim tasks, the trajectory is planned once from the first observation and executed open loop:
waypoints are tool-centre-point (TCP) targets with the gripper pointing straight down, solved by damped
least squares on a pure-JAX forward kinematics of the SO-101 chain (``so101.KINEMATIC_CHAIN``), then
interpolated in joint space at the control rate. Per-episode noise moves the waypoints (uniform,
``grasp_noise_m`` for the grasp, ``carry_noise_m`` for the lift and the drop over the bowl). How it moves is
an ``ExpertConfig``; everything an episode varies is drawn from its seed inside the pure plan (vmapped over worlds).

``ExpertConfig.scripted()`` (the default; seconds): pre-grasp 6 cm above the cube, open (1.2) -> descend to the
cube (0.8) -> close (0.6) -> lift 7 cm (0.8) -> over the bowl, TCP 8.5 cm high (1.2) -> open (0.6) -> wait
(0.4) -> back to the home pose (1.5) -> hold; smoothstep easing, 7.1 s in all.

``ExpertConfig.teleop()``: the pace and habits of a person teleoperating the arm with a leader arm, ~33 s of
motion (the study's episodes: ~337 frames at 10 Hz): a reaction pause, a slow approach that may miss and
correct, a pause, a two-stage careful descent, settling before and after closing, a slow lift, a carry that
may overshoot the bowl and correct, a pause, release, and the way home; per-episode speed, heights, gripper
opening and a slight sway; minimum-jerk easing. Waypoint times are then per episode (``episode_plan``).

Privileged observation: the expert reads the simulator truth that ``PickPlaceEnv`` puts in the observation,
``privileged.cube_pos`` (3,), ``privileged.cube_quat`` (4,), ``privileged.bowl_pos`` (3,) and
``privileged.episode_seed`` (uint32, the source of its noise), plus ``observation.state``. It says so with
``uses_privileged_obs = True``; ``jaxact.sim.evaluate`` hides those keys from every other policy. It never looks
at the cameras (``uses_images = False``): rollouts render only the worlds they keep video of.

Policy interface (``jaxact.models.policy.PolicyProtocol``, as every jaxact policy): ``state =
expert.initial_state(batch_size)``; ``action, state = expert.step(params, state, obs)`` with batched obs (B, ...)
and action (B, 6) in LeRobot units; ``params`` is ``expert.params`` (None: nothing is learned); ``program`` is the
expert itself (a frozen dataclass: compiled rollouts are cached on its settings); ``reset`` / ``select_action``
from ``PolicyBase``.
"""

from __future__ import annotations

import dataclasses
import math
import zlib

import jax
import jax.numpy as jnp
import numpy as np

from jaxact.features import OBS_STATE
from jaxact.models.policy import PolicyBase
from jaxact.sim import so101
from jaxact.sim.env import BOWL_POS, CUBE_POS, CUBE_QUAT, EPISODE_SEED

GRIPPER_OPEN_RAD = 0.6  # about a 5.5 cm gap between the pads
GRIPPER_SQUEEZE_RAD = so101.GRIPPER_CLOSED_RAD  # commanded when closing; the jaw stops on the cube


# --------------------------------------------------------------------------------------------- kinematics
def _quat_to_mat(q) -> np.ndarray:
    w, x, y, z = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


_CHAIN_POS = np.array([link[2] for link in so101.KINEMATIC_CHAIN[:5]], np.float32)  # shoulder .. gripper
_CHAIN_ROT = np.stack([_quat_to_mat(link[3]) for link in so101.KINEMATIC_CHAIN[:5]]).astype(np.float32)
_TCP = np.array(so101.TCP_IN_GRIPPER_M, np.float32)


def _rot_z(angle):
    c, s = jnp.cos(angle), jnp.sin(angle)
    zero, one = jnp.zeros_like(angle), jnp.ones_like(angle)
    return jnp.stack([jnp.stack([c, -s, zero]), jnp.stack([s, c, zero]), jnp.stack([zero, zero, one])])


def forward_kinematics(arm_q_rad: jax.Array) -> tuple[jax.Array, jax.Array]:
    """TCP position (3,) and gripper-body rotation (3, 3) in the world for the five arm joints (5,) in rad.

    The base sits at the world origin; each body is ``parent @ [R(quat), pos] @ Rz(q)``, as MuJoCo composes a
    body with a hinge about its local z at the body origin.
    """
    rot = jnp.eye(3, dtype=jnp.float32)
    pos = jnp.zeros(3, jnp.float32)
    for i in range(5):
        pos = pos + rot @ _CHAIN_POS[i]
        rot = rot @ _CHAIN_ROT[i] @ _rot_z(arm_q_rad[i])
    return pos + rot @ _TCP, rot


def _ik_residual(arm_q, target_pos, face_normal, jaw_weight, approach_weight, roll_rad=None):
    tcp, rot = forward_kinematics(arm_q)
    approach = -rot[:, 2]  # the gripper approaches along its local -z
    jaw = rot[:, 0]  # the jaws close along local x
    down = jnp.array([0.0, 0.0, -1.0])
    tangent = jnp.array([-face_normal[1], face_normal[0], 0.0])
    # zero when the jaw axis is along either horizontal face normal of the cube (yaw modulo 90 degrees)
    jaw_term = jaw_weight * (jaw @ face_normal) * (jaw @ tangent)
    terms = [tcp - target_pos, approach_weight * jnp.cross(approach, down), jaw_term[None]]
    if roll_rad is not None:  # hold the wrist roll joint (1 rad of roll weighs as 10 cm of TCP error)
        terms.append(0.1 * (arm_q[4] - roll_rad)[None])
    return jnp.concatenate(terms)


def solve_spd(matrix, rhs):
    """x with ``matrix @ x = rhs`` for a small symmetric positive-definite ``matrix``. Shapes: (n, n), (n,) -> (n,).

    An unrolled Cholesky factorisation and two substitutions in plain element ops: no pivoting, no loop and no
    solver custom call, so it stays a few fused kernels inside vmapped rollouts on any backend
    (``jnp.linalg.solve`` would put an LU's pivot gathers and a solver call inside the IK loop).
    """
    n = matrix.shape[0]
    lower = [[None] * n for _ in range(n)]
    for j in range(n):
        diagonal = matrix[j, j] - sum(lower[j][k] * lower[j][k] for k in range(j))
        lower[j][j] = jnp.sqrt(diagonal)
        for i in range(j + 1, n):
            lower[i][j] = (matrix[i, j] - sum(lower[i][k] * lower[j][k] for k in range(j))) / lower[j][j]
    y = [None] * n
    for i in range(n):  # lower @ y = rhs
        y[i] = (rhs[i] - sum(lower[i][k] * y[k] for k in range(i))) / lower[i][i]
    x = [None] * n
    for i in reversed(range(n)):  # lower.T @ x = y
        x[i] = (y[i] - sum(lower[k][i] * x[k] for k in range(i + 1, n))) / lower[i][i]
    return jnp.stack(x)


def solve_ik(target_pos, face_normal, seed_q, *, jaw_weight=0.3, approach_weight=0.5, iterations=60,
             damping=1e-4, roll_rad=None):
    """Damped-least-squares IK for a top-down TCP target. Shapes: (3,), (3,), (5,) -> (5,) rad, clipped.

    roll_rad: if given, also hold the wrist roll joint near this angle (rad).
    """
    lower, upper = so101.JOINT_LOWER_RAD[:5], so101.JOINT_UPPER_RAD[:5]
    jac_fn = jax.jacfwd(_ik_residual)

    def body(_, q):
        r = _ik_residual(q, target_pos, face_normal, jaw_weight, approach_weight, roll_rad)
        jac = jac_fn(q, target_pos, face_normal, jaw_weight, approach_weight, roll_rad)
        dq = solve_spd(jac.T @ jac + damping * jnp.eye(5), jac.T @ r)
        return jnp.clip(q - dq, lower, upper)

    return jax.lax.fori_loop(0, iterations, body, seed_q)


def ik_error(arm_q, target_pos) -> jax.Array:
    """Distance (m) between the TCP at ``arm_q`` and ``target_pos``."""
    return jnp.linalg.norm(forward_kinematics(arm_q)[0] - target_pos)


# ------------------------------------------------------------------------------------------------ motion
Range = tuple[float, float]
PROFILES = ("smoothstep", "minimum_jerk")
_MOVE, _CORRECT_GRASP, _CORRECT_BOWL, _HESITATE = "move", "correct_grasp", "correct_bowl", "hesitate"
_VARIATION_STREAM = 0x7E1E0  # fold_in data of the per-episode variation draws (apart from the waypoint noise)


@dataclasses.dataclass(frozen=True)
class ExpertTiming:
    """Base durations (s) of the motion segments at speed factor 1; a segment of 0 s is left out.

    start_s: still at the start (the operator's reaction). pregrasp_s: start -> above the cube, gripper opening.
    correct_s: each miss-and-correct move (above the cube, over the bowl), in the episodes that miss.
    hover_s: above the cube -> just over it, the careful descent's first part (0: straight to the grasp).
    descend_s: -> grasp height. settle_s: still at the grasp before closing and again after closing.
    close_s: gripper closing. lift_s. carry_s: -> over the bowl. release_s: gripper opening. wait_s: still.
    home_s: -> the home pose.
    """

    start_s: float = 0.0
    pregrasp_s: float = 1.2
    correct_s: float = 0.0
    hover_s: float = 0.0
    descend_s: float = 0.8
    settle_s: float = 0.0
    close_s: float = 0.6
    lift_s: float = 0.8
    carry_s: float = 1.2
    release_s: float = 0.6
    wait_s: float = 0.4
    home_s: float = 1.5


@dataclasses.dataclass(frozen=True)
class ExpertConfig:
    """How the expert moves. A range ``(lo, hi)`` is drawn uniformly per episode from the episode's seed
    (``lo == hi``: fixed); probabilities are per episode.

    Where (m above the cube's centre unless said): ``grasp_noise_m``, ``carry_noise_m`` (uniform waypoint noise
    of the grasp and of the lift / the drop over the bowl), ``pregrasp_height_m``, ``hover_height_m`` (used with
    ``timing.hover_s > 0``), ``grasp_height_m``, ``lift_height_m``, ``drop_height_m`` (TCP above the table),
    ``gripper_open_rad`` (how far the gripper opens). Wrist: ``grasp_roll_near_start`` grasps with the jaw
    alignment (of the four, 90 degrees apart, that fit the cube's faces) nearest the wrist's start roll, the least
    twist; ``keep_wrist_roll`` lifts and carries with the grasp's wrist roll (a person turns the base, not the
    wrist; False: the IK may roll the wrist).
    Pace: ``timing`` (base durations), ``speed_factor`` (log-uniform per episode; every duration is multiplied by
    it, > 1 is slower), ``duration_jitter`` (each segment also by U(1 - j, 1 + j)), ``profile`` (the joint-space
    easing between waypoints: ``"smoothstep"`` or ``"minimum_jerk"``, the bell-shaped speed of human reaching).
    Human-like mistakes: with ``correction_prob`` the first approach above the cube misses by
    ``approach_miss_m`` (horizontal, any direction) and ``approach_roll_miss_deg`` (wrist roll), and the carry
    overshoots the drop point by ``bowl_overshoot_m`` (along the carry), each then corrected in
    ``timing.correct_s``; with ``hesitation_prob`` the arm pauses ``hesitation_s`` above the cube and again over
    the bowl; ``tremor_deg``: amplitude of a slow sway of the arm joints (two sines per joint, 0.3-1.2 Hz),
    faded in over the first second and out over the last second of the motion.
    """

    grasp_noise_m: float = 0.003
    carry_noise_m: float = 0.01
    pregrasp_height_m: Range = (0.06, 0.06)
    hover_height_m: Range = (0.03, 0.03)
    grasp_height_m: float = 0.005
    lift_height_m: Range = (0.07, 0.07)
    drop_height_m: Range = (0.085, 0.085)
    gripper_open_rad: Range = (GRIPPER_OPEN_RAD, GRIPPER_OPEN_RAD)
    grasp_roll_near_start: bool = False
    keep_wrist_roll: bool = False
    timing: ExpertTiming = ExpertTiming()
    speed_factor: Range = (1.0, 1.0)
    duration_jitter: float = 0.0
    profile: str = "smoothstep"
    correction_prob: float = 0.0
    approach_miss_m: Range = (0.0, 0.0)
    approach_roll_miss_deg: Range = (0.0, 0.0)
    bowl_overshoot_m: Range = (0.0, 0.0)
    hesitation_prob: float = 0.0
    hesitation_s: Range = (0.0, 0.0)
    tremor_deg: float = 0.0

    @staticmethod
    def scripted() -> ExpertConfig:
        """The fast ACT-style script: fixed 7.1 s timing, waypoint noise only (the default)."""
        return ExpertConfig()

    @staticmethod
    def teleop() -> ExpertConfig:
        """Paced and varied like a person teleoperating an SO-101 with the leader arm: ~33 s per pick and place.

        Per episode: speed x0.8-1.25 and each segment +-10 %, a reaction pause at the start, approach and drop
        heights, gripper opening, a missed first approach (1-2 cm, 5-15 degrees of wrist roll) and a carry that
        overshoots the bowl (1-3 cm), each corrected (70 % of episodes each), pauses above the cube and over the
        bowl (50 % each, 0.4-1.5 s), a careful two-stage descent, settling before and after closing, the wrist
        turned the least way to the cube and held while carrying, and a 0.3 degree sway, with minimum-jerk easing.
        """
        return ExpertConfig(
            pregrasp_height_m=(0.05, 0.065), hover_height_m=(0.02, 0.028), lift_height_m=(0.06, 0.08),
            drop_height_m=(0.065, 0.09), gripper_open_rad=(0.5, 0.8), grasp_roll_near_start=True,
            keep_wrist_roll=True,
            timing=ExpertTiming(start_s=1.2, pregrasp_s=5.5, correct_s=1.5, hover_s=2.0, descend_s=3.0,
                                settle_s=0.5, close_s=1.5, lift_s=2.5, carry_s=5.0, release_s=1.2, wait_s=0.8,
                                home_s=5.7),
            speed_factor=(0.8, 1.25), duration_jitter=0.1, profile="minimum_jerk", correction_prob=0.7,
            approach_miss_m=(0.01, 0.02), approach_roll_miss_deg=(5.0, 15.0), bowl_overshoot_m=(0.01, 0.03),
            hesitation_prob=0.5, hesitation_s=(0.4, 1.5), tremor_deg=0.3)

    def __post_init__(self):
        ranges = ("pregrasp_height_m", "hover_height_m", "lift_height_m", "drop_height_m", "gripper_open_rad",
                  "speed_factor", "approach_miss_m", "approach_roll_miss_deg", "bowl_overshoot_m", "hesitation_s")
        for name in ranges:
            value = getattr(self, name)
            if len(value) != 2 or not 0 <= value[0] <= value[1]:
                raise ValueError(f"ExpertConfig.{name}: expected a range (lo, hi) with 0 <= lo <= hi, got {value}")
        if not self.speed_factor[0] > 0:
            raise ValueError(f"ExpertConfig.speed_factor: expected a positive range, got {self.speed_factor}")
        for name in ("correction_prob", "hesitation_prob"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"ExpertConfig.{name}: expected a probability in [0, 1], got {getattr(self, name)}")
        if not 0 <= self.duration_jitter < 1:
            raise ValueError(f"ExpertConfig.duration_jitter: expected 0 <= jitter < 1, got {self.duration_jitter}")
        if self.profile not in PROFILES:
            raise ValueError(f"ExpertConfig.profile: expected one of {PROFILES}, got {self.profile!r}")
        for name, value in dataclasses.asdict(self.timing).items():
            required = name in ("pregrasp_s", "descend_s", "close_s", "lift_s", "carry_s", "release_s", "home_s")
            if value < 0 or (required and value == 0):
                raise ValueError(f"ExpertConfig.timing.{name}: expected a duration {'>' if required else '>='} 0 s, "
                                 f"got {value}")
        if self.correction_prob > 0 and self.timing.correct_s == 0:
            raise ValueError("ExpertConfig.timing.correct_s: corrections (correction_prob > 0) need a duration > 0")
        if self.tremor_deg < 0:
            raise ValueError(f"ExpertConfig.tremor_deg: expected >= 0, got {self.tremor_deg}")

    @property
    def segments(self) -> tuple[tuple[str, str, float, str], ...]:
        """(segment, the pose it ends at, base duration s, kind) of every segment this config moves through.

        kind: ``"move"``, ``"correct_grasp"`` / ``"correct_bowl"`` (only in episodes that miss, else 0 s), or
        ``"hesitate"`` (``hesitation_s`` in episodes that pause, else 0 s).
        """
        t = self.timing
        corrections, hesitations = self.correction_prob > 0, self.hesitation_prob > 0
        sequence = [
            ("start", "start", t.start_s, _MOVE),
            ("pregrasp", "approach" if corrections else "pregrasp_open", t.pregrasp_s, _MOVE),
            ("correct_grasp", "pregrasp_open", t.correct_s, _CORRECT_GRASP) if corrections else None,
            ("hesitate_grasp", "pregrasp_open", 0.0, _HESITATE) if hesitations else None,
            ("hover", "hover_open", t.hover_s, _MOVE),
            ("descend", "grasp_open", t.descend_s, _MOVE),
            ("settle_open", "grasp_open", t.settle_s, _MOVE),
            ("close", "grasp_closed", t.close_s, _MOVE),
            ("settle_closed", "grasp_closed", t.settle_s, _MOVE),
            ("lift", "lift", t.lift_s, _MOVE),
            ("carry", "overshoot" if corrections else "drop_closed", t.carry_s, _MOVE),
            ("correct_bowl", "drop_closed", t.correct_s, _CORRECT_BOWL) if corrections else None,
            ("hesitate_bowl", "drop_closed", 0.0, _HESITATE) if hesitations else None,
            ("release", "drop_open", t.release_s, _MOVE),
            ("wait", "drop_open", t.wait_s, _MOVE),
            ("home", "home", t.home_s, _MOVE),
        ]
        return tuple(s for s in sequence if s is not None and (s[2] > 0 or s[3] == _HESITATE))

    @property
    def fixed_timing(self) -> bool:
        """True when every episode has the same waypoint times (no pace variation, corrections or pauses)."""
        return (self.speed_factor[0] == self.speed_factor[1] and self.duration_jitter == 0
                and self.correction_prob == 0 and self.hesitation_prob == 0)

    @property
    def max_duration_s(self) -> float:
        """The longest motion an episode can have (s): slowest speed, longest jitter, every correction and pause."""
        slowest = self.speed_factor[1] * (1.0 + self.duration_jitter)
        return float(sum(self.hesitation_s[1] if kind == _HESITATE else base * slowest
                         for _, _, base, kind in self.segments))


def _uniform(key, name: str, lo_hi: Range, shape: tuple[int, ...] = ()):
    """U(lo, hi) drawn from ``key`` folded with ``name`` (a fixed range gives the Python float, no draw)."""
    lo, hi = lo_hi
    if lo == hi and not shape:
        return lo
    return jax.random.uniform(jax.random.fold_in(key, zlib.crc32(name.encode())), shape, minval=lo, maxval=hi)


def _bernoulli(key, name: str, p: float):
    return jax.random.bernoulli(jax.random.fold_in(key, zlib.crc32(name.encode())), p)


def _ease(u, profile: str):
    if profile == "minimum_jerk":
        return u * u * u * (10.0 - 15.0 * u + 6.0 * u * u)
    return u * u * (3.0 - 2.0 * u)


# ------------------------------------------------------------------------------------------------ policy
@dataclasses.dataclass(frozen=True)
class ScriptedExpert(PolicyBase):
    """Open-loop IK waypoint expert (see the module docstring). Pure ``initial_state``/``step``.

    config: the motion (``ExpertConfig.scripted()``, the default, or ``ExpertConfig.teleop()``); seed: the
    expert's own seed, combined with each episode's ``privileged.episode_seed``.
    """

    control_hz: float = 10.0
    seed: int = 0
    config: ExpertConfig = ExpertConfig()

    uses_privileged_obs = True
    uses_images = False
    params = None

    @property
    def num_waypoints(self) -> int:
        return 1 + len(self.config.segments)

    @property
    def waypoint_times_s(self) -> np.ndarray:
        """(W,) times at which the arm reaches the waypoints, for a config with fixed timing."""
        if not self.config.fixed_timing:
            raise ValueError("ScriptedExpert.waypoint_times_s: this ExpertConfig varies the timing per episode; "
                             "read episode_plan(obs)['times_s'] (B, W) instead")
        speed = self.config.speed_factor[0]
        durations = [base * speed for _, _, base, _ in self.config.segments]
        return np.concatenate([[0.0], np.cumsum(durations)]).astype(np.float32)

    @property
    def duration_s(self) -> float:
        """The motion's duration (s): fixed timing's, else the longest an episode can take."""
        return float(self.waypoint_times_s[-1]) if self.config.fixed_timing else self.config.max_duration_s

    def initial_state(self, batch_size: int) -> dict[str, jax.Array]:
        """Step count (shared by the batch) and an empty episode plan (see ``episode_plan``)."""
        b, w = batch_size, self.num_waypoints
        state = {"step": jnp.zeros((), jnp.int32),
                 "plan_rad": jnp.zeros((b, w, so101.NUM_JOINTS), jnp.float32),
                 "times_s": jnp.zeros((b, w), jnp.float32)}
        if self.config.tremor_deg > 0:
            state["tremor_hz"] = jnp.zeros((b, 5, 2), jnp.float32)
            state["tremor_phase"] = jnp.zeros((b, 5, 2), jnp.float32)
        return state

    def plan(self, obs: dict[str, jax.Array]) -> jax.Array:
        """Joint-space waypoints (B, W, 6) in rad from a batched first observation."""
        return self.episode_plan(obs)["plan_rad"]

    def episode_plan(self, obs: dict[str, jax.Array]) -> dict[str, jax.Array]:
        """Each episode's plan from a batched first observation: ``plan_rad`` (B, W, 6) joint waypoints,
        ``times_s`` (B, W) when the arm reaches them and, with tremor, ``tremor_hz`` / ``tremor_phase`` (B, 5, 2).
        """
        return jax.vmap(self._plan_one)(obs[OBS_STATE], obs[CUBE_POS], obs[CUBE_QUAT], obs[BOWL_POS],
                                        obs[EPISODE_SEED])

    def _plan_one(self, state_units, cube_pos, cube_quat, bowl_pos, episode_seed):
        c = self.config
        start_rad = so101.lerobot_to_radians(state_units)
        key = jax.random.fold_in(jax.random.PRNGKey(self.seed), episode_seed)
        k_grasp, k_lift, k_drop = jax.random.split(key, 3)
        k_var = jax.random.fold_in(key, _VARIATION_STREAM)
        grasp_xy = cube_pos[:2] + jax.random.uniform(k_grasp, (2,), minval=-1.0, maxval=1.0) * c.grasp_noise_m
        lift_noise = jax.random.uniform(k_lift, (3,), minval=-1.0, maxval=1.0) * c.carry_noise_m
        drop_xy = bowl_pos[:2] + jax.random.uniform(k_drop, (2,), minval=-1.0, maxval=1.0) * c.carry_noise_m
        w, z = cube_quat[0], cube_quat[3]  # the cube rests flat: yaw only
        yaw = 2.0 * jnp.arctan2(z, w)
        face_normal = jnp.stack([jnp.cos(yaw), jnp.sin(yaw), 0.0])
        cube_z = cube_pos[2]

        def at(xy, height_m):
            return jnp.concatenate([xy, jnp.reshape(height_m, (1,))])

        def with_gripper(arm, gripper_rad):
            return jnp.concatenate([arm, jnp.reshape(jnp.asarray(gripper_rad, jnp.float32), (1,))])

        azimuth = jnp.arctan2(grasp_xy[1] - so101.PAN_AXIS_XY_M[1], grasp_xy[0] - so101.PAN_AXIS_XY_M[0])
        seed_q = jnp.stack([-azimuth, -0.3, 0.9, 1.2, 0.0])  # +pan turns the arm towards -y
        pregrasp_z = cube_z + _uniform(k_var, "pregrasp_height", c.pregrasp_height_m)
        pregrasp = solve_ik(at(grasp_xy, pregrasp_z), face_normal, seed_q, iterations=80)
        if c.grasp_roll_near_start:  # the cube's faces repeat every 90 degrees of roll: take the nearest
            quarter = math.pi / 2
            turn = jnp.round((start_rad[4] - pregrasp[4]) / quarter) * quarter
            pregrasp = solve_ik(at(grasp_xy, pregrasp_z), face_normal, pregrasp.at[4].add(turn), iterations=80)
        arm = {"pregrasp": pregrasp}
        names = {pose for _, pose, _, _ in c.segments}
        if "hover_open" in names:
            arm["hover"] = solve_ik(at(grasp_xy, cube_z + _uniform(k_var, "hover_height", c.hover_height_m)),
                                    face_normal, pregrasp)
        grasp = solve_ik(at(grasp_xy, cube_z + c.grasp_height_m), face_normal, arm.get("hover", pregrasp))
        carry_roll = grasp[4] if c.keep_wrist_roll else None
        lift = solve_ik(at(grasp_xy, cube_z + _uniform(k_var, "lift_height", c.lift_height_m)) + lift_noise,
                        face_normal, grasp, jaw_weight=0.0, approach_weight=0.05, roll_rad=carry_roll)
        drop_seed = lift.at[0].set(-jnp.arctan2(drop_xy[1] - so101.PAN_AXIS_XY_M[1],
                                                drop_xy[0] - so101.PAN_AXIS_XY_M[0]))
        drop_height = _uniform(k_var, "drop_height", c.drop_height_m)
        drop = solve_ik(at(drop_xy, drop_height), face_normal, drop_seed, jaw_weight=0.0, approach_weight=0.05,
                        iterations=80, roll_rad=carry_roll)
        corrected = {}
        if "approach" in names:  # a first approach that misses, corrected above the cube
            corrected[_CORRECT_GRASP] = _bernoulli(k_var, "correct_grasp", c.correction_prob)
            miss_angle = _uniform(k_var, "approach_miss_angle", (-math.pi, math.pi), (1,))[0]
            miss = _uniform(k_var, "approach_miss", c.approach_miss_m) * jnp.stack([jnp.cos(miss_angle),
                                                                                   jnp.sin(miss_angle)])
            roll_sign = jnp.where(_bernoulli(k_var, "approach_roll_sign", 0.5), 1.0, -1.0)
            roll_miss = roll_sign * jnp.deg2rad(_uniform(k_var, "approach_roll_miss", c.approach_roll_miss_deg))
            approach = solve_ik(at(grasp_xy + miss, pregrasp_z), face_normal, pregrasp)
            approach = approach.at[4].add(roll_miss)
            arm["approach"] = jnp.where(corrected[_CORRECT_GRASP], approach, pregrasp)
        if "overshoot" in names:  # a carry past the drop point, corrected over the bowl
            corrected[_CORRECT_BOWL] = _bernoulli(k_var, "correct_bowl", c.correction_prob)
            carry = drop_xy - grasp_xy
            angle = (jnp.arctan2(carry[1], carry[0])
                     + _uniform(k_var, "bowl_overshoot_angle", (-0.5, 0.5), (1,))[0])
            past = _uniform(k_var, "bowl_overshoot", c.bowl_overshoot_m) * jnp.stack([jnp.cos(angle),
                                                                                     jnp.sin(angle)])
            overshoot = solve_ik(at(drop_xy + past, drop_height), face_normal, drop, jaw_weight=0.0,
                                 approach_weight=0.05, roll_rad=carry_roll)
            arm["overshoot"] = jnp.where(corrected[_CORRECT_BOWL], overshoot, drop)

        open_ = _uniform(k_var, "gripper_open", c.gripper_open_rad)
        closed = GRIPPER_SQUEEZE_RAD
        poses = {"start": start_rad, "home": jnp.asarray(so101.HOME_QPOS_RAD),
                 "pregrasp_open": with_gripper(pregrasp, open_), "grasp_open": with_gripper(grasp, open_),
                 "grasp_closed": with_gripper(grasp, closed), "lift": with_gripper(lift, closed),
                 "drop_closed": with_gripper(drop, closed), "drop_open": with_gripper(drop, open_)}
        for name, pose in (("approach", "approach"), ("hover_open", "hover"), ("overshoot", "overshoot")):
            if name in names:
                poses[name] = with_gripper(arm[pose], closed if name == "overshoot" else open_)

        speed = _uniform(k_var, "speed_factor", tuple(math.log(s) for s in c.speed_factor))
        speed = math.exp(speed) if isinstance(speed, float) else jnp.exp(speed)
        durations = []
        for segment, _, base_s, kind in c.segments:
            if kind == _HESITATE:
                pause = _uniform(k_var, segment, c.hesitation_s)
                durations.append(jnp.where(_bernoulli(k_var, segment + "_happens", c.hesitation_prob), pause, 0.0))
                continue
            jitter = _uniform(k_var, segment + "_jitter", (1.0 - c.duration_jitter, 1.0 + c.duration_jitter))
            duration = base_s * speed * jitter
            durations.append(jnp.where(corrected[kind], duration, 0.0) if kind in corrected else duration)
        if all(isinstance(d, float) for d in durations):
            times = jnp.asarray(np.concatenate([[0.0], np.cumsum(durations)]).astype(np.float32))
        else:
            times = jnp.concatenate([jnp.zeros(1), jnp.cumsum(jnp.stack(durations))]).astype(jnp.float32)
        plan = {"plan_rad": jnp.stack([start_rad] + [poses[pose] for _, pose, _, _ in c.segments]).astype(
                    jnp.float32),
                "times_s": times}
        if c.tremor_deg > 0:
            plan["tremor_hz"] = _uniform(k_var, "tremor_hz", (0.3, 1.2), (5, 2))
            plan["tremor_phase"] = _uniform(k_var, "tremor_phase", (0.0, 2.0 * math.pi), (5, 2))
        return plan

    def targets_at(self, plan_rad: jax.Array, time_s: jax.Array, times_s: jax.Array | None = None) -> jax.Array:
        """Joint targets (B, 6) in rad at ``time_s`` (scalar or (B,)): eased between consecutive waypoints.

        times_s: waypoint times (W,) or (B, W); default ``waypoint_times_s`` (fixed timing only).
        """
        times = jnp.asarray(self.waypoint_times_s) if times_s is None else jnp.asarray(times_s, jnp.float32)
        times = jnp.broadcast_to(times, plan_rad.shape[:2])
        time_s = jnp.broadcast_to(jnp.asarray(time_s, jnp.float32), plan_rad.shape[:1])
        return jax.vmap(self._target_one)(plan_rad, times, time_s)

    def _target_one(self, plan_rad, times, time_s):
        # The segment as a count and a one-hot selection, not searchsorted + indexing: searchsorted's bisection
        # is a loop, and a dynamic slice indexed by it inside a scan fails to compile on XLA:GPU
        # (openxla/xla#49299). Each sum has one nonzero term, so the selection is exact. A segment of 0 s
        # (a correction or pause an episode skips) is never selected: the count passes it.
        n = times.shape[0]
        segment = jnp.clip(jnp.sum(times <= time_s) - 1, 0, n - 2)
        weight = (jnp.arange(n - 1) == segment).astype(jnp.float32)  # (W - 1,) one-hot
        t0, t1 = jnp.sum(weight * times[:-1]), jnp.sum(weight * times[1:])
        u = _ease(jnp.clip((time_s - t0) / jnp.maximum(t1 - t0, 1e-6), 0.0, 1.0), self.config.profile)
        q0 = jnp.sum(weight[:, None] * plan_rad[:-1], axis=0)
        q1 = jnp.sum(weight[:, None] * plan_rad[1:], axis=0)
        return q0 + u * (q1 - q0)

    def tremor_rad(self, plan: dict[str, jax.Array], time_s: jax.Array) -> jax.Array:
        """The arm joints' sway (B, 5) in rad at ``time_s`` (B,), faded in and out over a second at each end."""
        end_s = plan["times_s"][:, -1]
        fade = jnp.clip(jnp.minimum(time_s, end_s - time_s), 0.0, 1.0)
        waves = jnp.sin(2.0 * math.pi * plan["tremor_hz"] * time_s[:, None, None] + plan["tremor_phase"])
        return math.radians(self.config.tremor_deg) * 0.5 * fade[:, None] * waves.sum(-1)

    def step(self, params, state: dict[str, jax.Array], obs: dict[str, jax.Array]):
        """One control step for the batch: (action (B, 6) in LeRobot units, new state)."""
        del params
        missing = [k for k in (OBS_STATE, CUBE_POS, CUBE_QUAT, BOWL_POS, EPISODE_SEED) if k not in obs]
        if missing:
            raise KeyError(f"ScriptedExpert.step: observation lacks {missing}; the expert needs the privileged "
                           f"keys of jaxact.sim.env.PickPlaceEnv")
        plan_keys = [k for k in state if k != "step"]
        plan = jax.lax.cond(state["step"] == 0, lambda: self.episode_plan(obs),
                            lambda: {k: state[k] for k in plan_keys})
        # Aim at where the arm should be at the end of this control period.
        time_s = (state["step"] + 1).astype(jnp.float32) / self.control_hz
        time_s = jnp.minimum(time_s, plan["times_s"][:, -1])
        targets = self.targets_at(plan["plan_rad"], time_s, plan["times_s"])
        if self.config.tremor_deg > 0:
            targets = targets.at[:, :5].add(self.tremor_rad(plan, time_s))
        action = so101.radians_to_lerobot(targets)
        return action, {"step": state["step"] + 1, **plan}
