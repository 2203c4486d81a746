"""A scripted pick-and-place expert for the SO-101 scene: IK waypoints with noise, run as a pure policy.

As in ACT's scripted sim tasks, the trajectory is planned once from the first observation and executed open loop:
waypoints are tool-centre-point (TCP) targets with the gripper pointing straight down, solved by damped
least squares on a pure-JAX forward kinematics of the SO-101 chain (``so101.KINEMATIC_CHAIN``), then
interpolated in joint space (smoothstep) at the control rate. Per-episode noise moves the waypoints
(uniform, ``grasp_noise_m`` for the grasp, ``carry_noise_m`` for the lift and the drop over the bowl).

Waypoints (seconds at the default timing): pre-grasp 6 cm above the cube, open (1.2) -> descend to the cube
(0.8) -> close (0.6) -> lift 7 cm (0.8) -> over the bowl, TCP 8.5 cm high (1.2) -> open (0.6) -> wait (0.4)
-> back to the home pose (1.5) -> hold.

Privileged observation: the expert reads the simulator truth that ``PickPlaceEnv`` puts in the observation,
``privileged.cube_pos`` (3,), ``privileged.cube_quat`` (4,), ``privileged.bowl_pos`` (3,) and
``privileged.episode_seed`` (uint32, the source of its noise), plus ``observation.state``. It says so with
``uses_privileged_obs = True``; ``jaxact.sim.evaluate`` hides those keys from every other policy.

Policy interface (``jaxact.models.policy.PolicyProtocol``, as every jaxact policy): ``state =
expert.initial_state(batch_size)``; ``action, state = expert.step(params, state, obs)`` with batched obs (B, ...)
and action (B, 6) in LeRobot units; ``params`` is ``expert.params`` (None: nothing is learned); ``program`` is the
expert itself (a frozen dataclass: compiled rollouts are cached on its settings); ``reset`` / ``select_action``
from ``PolicyBase``.
"""

from __future__ import annotations

import dataclasses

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


def _ik_residual(arm_q, target_pos, face_normal, jaw_weight, approach_weight):
    tcp, rot = forward_kinematics(arm_q)
    approach = -rot[:, 2]  # the gripper approaches along its local -z
    jaw = rot[:, 0]  # the jaws close along local x
    down = jnp.array([0.0, 0.0, -1.0])
    tangent = jnp.array([-face_normal[1], face_normal[0], 0.0])
    # zero when the jaw axis is along either horizontal face normal of the cube (yaw modulo 90 degrees)
    jaw_term = jaw_weight * (jaw @ face_normal) * (jaw @ tangent)
    return jnp.concatenate([tcp - target_pos, approach_weight * jnp.cross(approach, down), jaw_term[None]])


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
             damping=1e-4):
    """Damped-least-squares IK for a top-down TCP target. Shapes: (3,), (3,), (5,) -> (5,) rad, clipped."""
    lower, upper = so101.JOINT_LOWER_RAD[:5], so101.JOINT_UPPER_RAD[:5]
    jac_fn = jax.jacfwd(_ik_residual)

    def body(_, q):
        r = _ik_residual(q, target_pos, face_normal, jaw_weight, approach_weight)
        jac = jac_fn(q, target_pos, face_normal, jaw_weight, approach_weight)
        dq = solve_spd(jac.T @ jac + damping * jnp.eye(5), jac.T @ r)
        return jnp.clip(q - dq, lower, upper)

    return jax.lax.fori_loop(0, iterations, body, seed_q)


def ik_error(arm_q, target_pos) -> jax.Array:
    """Distance (m) between the TCP at ``arm_q`` and ``target_pos``."""
    return jnp.linalg.norm(forward_kinematics(arm_q)[0] - target_pos)


# ------------------------------------------------------------------------------------------------ policy
@dataclasses.dataclass(frozen=True)
class ExpertTiming:
    """Durations (s) of the waypoint segments."""

    pregrasp_s: float = 1.2
    descend_s: float = 0.8
    close_s: float = 0.6
    lift_s: float = 0.8
    carry_s: float = 1.2
    release_s: float = 0.6
    wait_s: float = 0.4
    home_s: float = 1.5


@dataclasses.dataclass(frozen=True)
class ScriptedExpert(PolicyBase):
    """Open-loop IK waypoint expert (see the module docstring). Pure ``initial_state``/``step``."""

    control_hz: float = 10.0
    grasp_noise_m: float = 0.003
    carry_noise_m: float = 0.01
    pregrasp_height_m: float = 0.06
    grasp_height_m: float = 0.005
    lift_height_m: float = 0.07
    drop_height_m: float = 0.085
    seed: int = 0
    timing: ExpertTiming = ExpertTiming()

    uses_privileged_obs = True
    params = None

    @property
    def waypoint_times_s(self) -> np.ndarray:
        """(9,) times at which the arm reaches waypoints 0 (start) .. 8 (home)."""
        t = self.timing
        durations = [t.pregrasp_s, t.descend_s, t.close_s, t.lift_s, t.carry_s, t.release_s, t.wait_s, t.home_s]
        return np.concatenate([[0.0], np.cumsum(durations)]).astype(np.float32)

    @property
    def duration_s(self) -> float:
        return float(self.waypoint_times_s[-1])

    def initial_state(self, batch_size: int) -> dict[str, jax.Array]:
        """Step count (shared by the batch) and an empty plan of joint targets (B, 9, 6) in rad."""
        return {"step": jnp.zeros((), jnp.int32),
                "plan_rad": jnp.zeros((batch_size, len(self.waypoint_times_s), so101.NUM_JOINTS), jnp.float32)}

    def plan(self, obs: dict[str, jax.Array]) -> jax.Array:
        """Joint-space waypoints (B, 9, 6) in rad from a batched first observation."""
        return jax.vmap(self._plan_one)(obs[OBS_STATE], obs[CUBE_POS], obs[CUBE_QUAT], obs[BOWL_POS],
                                        obs[EPISODE_SEED])

    def _plan_one(self, state_units, cube_pos, cube_quat, bowl_pos, episode_seed):
        start_rad = so101.lerobot_to_radians(state_units)
        key = jax.random.fold_in(jax.random.PRNGKey(self.seed), episode_seed)
        k_grasp, k_lift, k_drop = jax.random.split(key, 3)
        grasp_xy = cube_pos[:2] + jax.random.uniform(k_grasp, (2,), minval=-1.0, maxval=1.0) * self.grasp_noise_m
        lift_noise = jax.random.uniform(k_lift, (3,), minval=-1.0, maxval=1.0) * self.carry_noise_m
        drop_xy = bowl_pos[:2] + jax.random.uniform(k_drop, (2,), minval=-1.0, maxval=1.0) * self.carry_noise_m
        w, z = cube_quat[0], cube_quat[3]  # the cube rests flat: yaw only
        yaw = 2.0 * jnp.arctan2(z, w)
        face_normal = jnp.stack([jnp.cos(yaw), jnp.sin(yaw), 0.0])
        cube_z = cube_pos[2]

        azimuth = jnp.arctan2(grasp_xy[1] - so101.PAN_AXIS_XY_M[1], grasp_xy[0] - so101.PAN_AXIS_XY_M[0])
        seed_q = jnp.stack([-azimuth, -0.3, 0.9, 1.2, 0.0])  # +pan turns the arm towards -y
        pregrasp = solve_ik(jnp.concatenate([grasp_xy, (cube_z + self.pregrasp_height_m)[None]]), face_normal,
                            seed_q, iterations=80)
        grasp = solve_ik(jnp.concatenate([grasp_xy, (cube_z + self.grasp_height_m)[None]]), face_normal, pregrasp)
        lift = solve_ik(jnp.concatenate([grasp_xy, (cube_z + self.lift_height_m)[None]]) + lift_noise,
                        face_normal, grasp, jaw_weight=0.0, approach_weight=0.05)
        drop_seed = lift.at[0].set(-jnp.arctan2(drop_xy[1] - so101.PAN_AXIS_XY_M[1],
                                                drop_xy[0] - so101.PAN_AXIS_XY_M[0]))
        drop = solve_ik(jnp.concatenate([drop_xy, jnp.array([self.drop_height_m])]), face_normal, drop_seed,
                        jaw_weight=0.0, approach_weight=0.05, iterations=80)

        def with_gripper(arm, gripper_rad):
            return jnp.concatenate([arm, jnp.array([gripper_rad], jnp.float32)])

        home = jnp.asarray(so101.HOME_QPOS_RAD)
        open_, closed = GRIPPER_OPEN_RAD, GRIPPER_SQUEEZE_RAD
        return jnp.stack([
            start_rad,
            with_gripper(pregrasp, open_),
            with_gripper(grasp, open_),
            with_gripper(grasp, closed),
            with_gripper(lift, closed),
            with_gripper(drop, closed),
            with_gripper(drop, open_),
            with_gripper(drop, open_),
            home,
        ]).astype(jnp.float32)

    def targets_at(self, plan_rad: jax.Array, time_s: jax.Array) -> jax.Array:
        """Joint targets (B, 6) in rad at ``time_s``: smoothstep between consecutive waypoints."""
        times = jnp.asarray(self.waypoint_times_s)
        # The segment as a count and a one-hot selection, not searchsorted + indexing: searchsorted's bisection
        # is a loop, and a dynamic slice indexed by it inside a scan fails to compile on XLA:GPU
        # (openxla/xla#49299). Each sum has one nonzero term, so the selection is exact.
        segment = jnp.clip(jnp.sum(times <= time_s) - 1, 0, len(times) - 2)
        weight = (jnp.arange(len(times) - 1) == segment).astype(jnp.float32)  # (W - 1,) one-hot
        t0, t1 = jnp.sum(weight * times[:-1]), jnp.sum(weight * times[1:])
        u = jnp.clip((time_s - t0) / (t1 - t0), 0.0, 1.0)
        u = u * u * (3.0 - 2.0 * u)
        q0 = jnp.sum(weight[None, :, None] * plan_rad[:, :-1], axis=1)
        q1 = jnp.sum(weight[None, :, None] * plan_rad[:, 1:], axis=1)
        return q0 + u * (q1 - q0)

    def step(self, params, state: dict[str, jax.Array], obs: dict[str, jax.Array]):
        """One control step for the batch: (action (B, 6) in LeRobot units, new state)."""
        del params
        missing = [k for k in (OBS_STATE, CUBE_POS, CUBE_QUAT, BOWL_POS, EPISODE_SEED) if k not in obs]
        if missing:
            raise KeyError(f"ScriptedExpert.step: observation lacks {missing}; the expert needs the privileged "
                           f"keys of jaxact.sim.env.PickPlaceEnv")
        plan_rad = jax.lax.cond(state["step"] == 0, lambda: self.plan(obs), lambda: state["plan_rad"])
        # Aim at where the arm should be at the end of this control period.
        time_s = (state["step"] + 1).astype(jnp.float32) / self.control_hz
        time_s = jnp.minimum(time_s, self.duration_s)
        action = so101.radians_to_lerobot(self.targets_at(plan_rad, time_s))
        return action, {"step": state["step"] + 1, "plan_rad": plan_rad}
