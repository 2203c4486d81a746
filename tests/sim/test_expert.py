"""The scripted expert: its kinematics match MuJoCo's, its IK reaches top-down grasps, its noise is seeded, and it
picks and places in MJX (batched, in distribution)."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from jaxact.features import OBS_STATE
from jaxact.sim import ScriptedExpert, expert, so101
from jaxact.sim import env as env_lib
from sim_cases import EXPERT_EPISODES, expert_physics_run


def test_forward_kinematics_matches_mujoco():
    m = so101.load_model()
    d = mujoco.MjData(m)
    rng = np.random.default_rng(0)
    fk = jax.jit(expert.forward_kinematics)
    for _ in range(5):
        q = rng.uniform(so101.JOINT_LOWER_RAD, so101.JOINT_UPPER_RAD)
        d.qpos[:6] = q
        mujoco.mj_forward(m, d)
        tcp, rot = fk(jnp.asarray(q[:5], jnp.float32))
        np.testing.assert_allclose(tcp, d.site("tcp").xpos, atol=1e-6)
        np.testing.assert_allclose(rot, d.body("gripper").xmat.reshape(3, 3), atol=1e-6)


def test_ik_reaches_top_down_grasps_aligned_with_a_cube_face():
    rng = np.random.default_rng(1)
    n = 16
    radius = rng.uniform(*env_lib.CUBE_RADIUS_M, n)
    azimuth = rng.uniform(*env_lib.CUBE_AZIMUTH_RAD, n)
    yaw = rng.uniform(*env_lib.CUBE_YAW_RAD, n)
    target = np.stack([so101.PAN_AXIS_XY_M[0] + radius * np.cos(azimuth), radius * np.sin(azimuth),
                       np.full(n, 0.0177)], 1).astype(np.float32)
    normal = np.stack([np.cos(yaw), np.sin(yaw), np.zeros(n)], 1).astype(np.float32)
    seed = np.stack([-azimuth, np.full(n, -0.3), np.full(n, 0.9), np.full(n, 1.2), np.zeros(n)], 1).astype(np.float32)
    q = jax.jit(jax.vmap(lambda t, f, s: expert.solve_ik(t, f, s, iterations=80)))(target, normal, seed)
    tcp, rot = jax.vmap(expert.forward_kinematics)(q)
    assert np.abs(np.asarray(tcp) - target).max() < 1e-3  # within 1 mm
    approach = -np.asarray(rot)[:, :, 2]
    assert (approach[:, 2] < -np.cos(np.radians(1.0))).all()  # pointing down within 1 degree
    jaw = np.asarray(rot)[:, :, 0]
    # the jaw axis lies along one of the cube's face normals (yaw modulo 90 degrees), within 2 degrees
    tangent = np.stack([-normal[:, 1], normal[:, 0], np.zeros(n)], 1)
    cos_to_face = np.maximum(np.abs((jaw * normal).sum(1)), np.abs((jaw * tangent).sum(1)))
    assert (cos_to_face > np.cos(np.radians(2.0))).all()
    q = np.asarray(q)
    assert ((q >= so101.JOINT_LOWER_RAD[:5] - 1e-6) & (q <= so101.JOINT_UPPER_RAD[:5] + 1e-6)).all()


def _fake_obs(seeds, cube_xy=(0.22, 0.09)):
    b = len(seeds)
    return {OBS_STATE: jnp.tile(jnp.asarray(so101.HOME_LEROBOT), (b, 1)),
            env_lib.CUBE_POS: jnp.tile(jnp.array([*cube_xy, so101.CUBE_HALF_SIZE_M]), (b, 1)),
            env_lib.CUBE_QUAT: jnp.tile(jnp.array([1.0, 0.0, 0.0, 0.0]), (b, 1)),
            env_lib.BOWL_POS: jnp.tile(jnp.array([0.2, -0.1, 0.0]), (b, 1)),
            env_lib.EPISODE_SEED: jnp.asarray(seeds, jnp.uint32)}


def test_waypoint_noise_is_seeded_and_bounded():
    policy = ScriptedExpert()
    plan = jax.jit(policy.plan)(_fake_obs([7, 7, 8]))
    np.testing.assert_array_equal(plan[0], plan[1])  # same episode seed, same plan
    assert not np.allclose(plan[0], plan[2])  # another seed moves the waypoints
    np.testing.assert_allclose(plan[:, 0], so101.lerobot_to_radians(jnp.asarray(so101.HOME_LEROBOT))[None].repeat(3, 0),
                               atol=1e-5)  # starts where the arm is
    grasp_tcp = jax.vmap(expert.forward_kinematics)(plan[:, 2, :5])[0]
    offset = np.asarray(grasp_tcp[:, :2]) - np.array([0.22, 0.09])
    assert (np.abs(offset) <= policy.grasp_noise_m + 1e-3).all()
    np.testing.assert_allclose(plan[:, 8], np.tile(so101.HOME_QPOS_RAD, (3, 1)))  # ends at home
    noiseless = jax.jit(ScriptedExpert(grasp_noise_m=0.0, carry_noise_m=0.0).plan)(_fake_obs([7, 8]))
    np.testing.assert_allclose(noiseless[0], noiseless[1], atol=1e-6)


def test_expert_step_needs_the_privileged_observation():
    policy = ScriptedExpert()
    obs = _fake_obs([1])
    del obs[env_lib.CUBE_POS]
    with pytest.raises(KeyError, match="privileged.cube_pos"):
        policy.step(None, policy.initial_state(1), obs)


def test_expert_picks_places_and_returns_home_in_mjx():
    result = expert_physics_run()
    assert result["full"]["successes"] == EXPERT_EPISODES, result.table()
    for row in result.episodes:
        assert row["pick_step"] < row["place_step"] < row["home_step"] <= result.summary["num_steps"]


def _primitives(jaxpr) -> set[str]:
    names = set()
    for eqn in jaxpr.eqns:
        names.add(eqn.primitive.name)
        for value in eqn.params.values():
            for item in value if isinstance(value, (tuple, list)) else (value,):
                inner = getattr(item, "jaxpr", None)  # ClosedJaxpr.jaxpr or a Jaxpr's own eqns
                if inner is not None or hasattr(item, "eqns"):
                    names |= _primitives(item if inner is None else getattr(inner, "jaxpr", inner))
    return names


def test_waypoint_interpolation_is_smoothstep_between_waypoints_without_a_loop():
    """targets_at equals the searchsorted formulation at every time, and traces to no while loop: a dynamic slice
    indexed by a loop's result inside the rollout scan does not compile on XLA:GPU (openxla/xla#49299)."""
    policy = ScriptedExpert()
    times = jnp.asarray(policy.waypoint_times_s)
    plan = jnp.asarray(np.random.default_rng(0).normal(size=(3, len(times), 6)), jnp.float32)

    def searchsorted_reference(time_s):
        segment = jnp.clip(jnp.searchsorted(times, time_s, side="right") - 1, 0, len(times) - 2)
        u = jnp.clip((time_s - times[segment]) / (times[segment + 1] - times[segment]), 0.0, 1.0)
        u = u * u * (3.0 - 2.0 * u)
        return plan[:, segment] + u * (plan[:, segment + 1] - plan[:, segment])

    for time_s in [*np.linspace(-0.5, float(times[-1]) + 1.0, 61), *policy.waypoint_times_s]:
        np.testing.assert_allclose(policy.targets_at(plan, jnp.float32(time_s)),
                                   searchsorted_reference(jnp.float32(time_s)), rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(policy.targets_at(plan, times[0]), plan[:, 0], rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(policy.targets_at(plan, times[-1] + 5.0), plan[:, -1], rtol=1e-6, atol=1e-7)
    jaxpr = jax.make_jaxpr(policy.targets_at)(plan, jnp.float32(1.0)).jaxpr
    assert not _primitives(jaxpr) & {"while", "scan"}, _primitives(jaxpr)


def test_ik_step_solve_is_a_loop_free_cholesky():
    """solve_spd equals numpy's solve on damped normal equations like the IK's, and lowers to plain element ops:
    no LU pivot gathers or solver custom calls inside the IK loop of a GPU rollout."""
    rng = np.random.default_rng(1)
    jac = rng.normal(size=(64, 7, 5)).astype(np.float32)
    rhs = rng.normal(size=(64, 5)).astype(np.float32)
    matrix = np.einsum("bki,bkj->bij", jac, jac) + 1e-4 * np.eye(5, dtype=np.float32)
    x = jax.jit(jax.vmap(expert.solve_spd))(matrix, rhs)
    np.testing.assert_allclose(x, np.linalg.solve(matrix.astype(np.float64), rhs.astype(np.float64)[..., None])[..., 0],
                               rtol=2e-3, atol=1e-4)
    jaxpr = jax.make_jaxpr(expert.solve_spd)(matrix[0], rhs[0]).jaxpr
    assert not _primitives(jaxpr) & {"while", "scan", "custom_linear_solve", "lu", "cholesky",
                                     "triangular_solve", "gather"}, _primitives(jaxpr)
