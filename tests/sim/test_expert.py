"""The scripted expert: its kinematics match MuJoCo's, its IK reaches top-down grasps, its noise is seeded, it
picks and places in MJX (batched, in distribution), and its teleoperation preset moves at a person's pace with
a person's variation and still completes the task."""

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from jaxact.features import OBS_STATE
from jaxact.sim import ScriptedExpert, expert, so101
from jaxact.sim import env as env_lib
from jaxact.sim.collect import demo_lengths
from jaxact.sim.env import EnvConfig
from jaxact.sim.expert import ExpertConfig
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
    assert (np.abs(offset) <= policy.config.grasp_noise_m + 1e-3).all()
    np.testing.assert_allclose(plan[:, 8], np.tile(so101.HOME_QPOS_RAD, (3, 1)))  # ends at home
    exact = ScriptedExpert(config=dataclasses.replace(ExpertConfig.scripted(), grasp_noise_m=0.0, carry_noise_m=0.0))
    noiseless = jax.jit(exact.plan)(_fake_obs([7, 8]))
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


# ------------------------------------------------------------------------------------- teleoperation pace
TELEOP_EPISODES = 6


@pytest.fixture(scope="module")
def teleop_demos():
    """The teleop expert's actions and plans for 6 in-distribution scenes of the study env (no MJX: the scenes are
    drawn with ``sample_scene`` and the open-loop actions need only the first observation)."""
    env = env_lib.PickPlaceEnv(dataclasses.replace(EnvConfig.study(), render=False))
    policy = ScriptedExpert(config=ExpertConfig.teleop())
    n, steps = TELEOP_EPISODES, env.config.episode_steps

    @jax.jit
    def run(keys):
        cube_pose, fields = jax.vmap(env.sample_scene)(keys)
        obs = {OBS_STATE: jnp.tile(jnp.asarray(so101.HOME_LEROBOT), (n, 1)), env_lib.CUBE_POS: cube_pose[:, :3],
               env_lib.CUBE_QUAT: cube_pose[:, 3:], env_lib.BOWL_POS: fields["body_pos"][:, env.bowl_body],
               env_lib.EPISODE_SEED: jnp.arange(n, dtype=jnp.uint32)}

        def body(policy_state, _):
            action, policy_state = policy.step(None, policy_state, obs)
            return policy_state, action

        final, actions = jax.lax.scan(body, policy.initial_state(n), None, length=steps)
        return actions, final, jax.vmap(env.initial_qpos)(cube_pose), fields["body_pos"]

    actions, final, qpos, body_pos = jax.device_get(run(jax.random.split(jax.random.PRNGKey(5), n)))
    return {"env": env, "policy": policy, "actions": actions, "plan": final, "qpos": qpos, "body_pos": body_pos}


def test_teleop_expert_picks_places_and_returns_home_in_the_study_scenes(teleop_demos):
    env, actions = teleop_demos["env"], teleop_demos["actions"]
    flags = env.replay_in_mujoco(actions[:, :4], teleop_demos["qpos"][:4], teleop_demos["body_pos"][:4])
    assert flags["picked"][-1].all() and flags["placed"][-1].all()
    assert flags["returned_home"][-1].sum() >= 3, flags["returned_home"][-1]
    lengths = demo_lengths(actions, env.config.control_hz, idle_tail_s=1.0)
    for w in np.flatnonzero(flags["returned_home"][-1]):
        assert flags["returned_home"][lengths[w] - 1, w]  # the written demonstration ends after it is complete


def test_teleop_episodes_differ_in_pace_and_fit_the_study_horizon(teleop_demos):
    env, policy, plan = teleop_demos["env"], teleop_demos["policy"], teleop_demos["plan"]
    end_s = plan["times_s"][:, -1]
    assert end_s.max() - end_s.min() > 2.0, end_s  # the pace differs between episodes (seeds)
    assert 250 <= np.median(end_s) * env.config.control_hz <= 420  # ~34 s, the study's ~337 frames at 10 Hz
    segment_s = np.diff(plan["times_s"], axis=1)  # (B, segments)
    names = [name for name, _, _, _ in policy.config.segments]
    for optional in ("correct_grasp", "hesitate_grasp", "correct_bowl", "hesitate_bowl"):
        assert optional in names
    skipped = segment_s[:, [names.index(n) for n in ("correct_grasp", "hesitate_grasp", "correct_bowl",
                                                     "hesitate_bowl")]] == 0
    assert skipped.any() and not skipped.all()  # some episodes miss and pause, others do not
    # the demonstrations end when the motion does, and the longest possible one fits the study's episodes
    lengths = demo_lengths(teleop_demos["actions"], env.config.control_hz, idle_tail_s=0.0)
    np.testing.assert_allclose(lengths, np.ceil(end_s * env.config.control_hz - 1e-3), atol=1)
    assert policy.config.max_duration_s * env.config.control_hz + 10 <= env.config.episode_steps
    # a person's pace: no joint goal moves faster than 60 deg/s, and the motion takes 4x the script's 7.1 s
    speed_deg_s = np.abs(np.diff(teleop_demos["actions"][:, :, :5], axis=0)).max() * env.config.control_hz
    assert speed_deg_s < 60.0, speed_deg_s
    assert np.median(end_s) > 4 * ScriptedExpert().duration_s


def test_teleop_misses_then_corrects_above_the_cube_and_over_the_bowl(teleop_demos):
    policy, plan = teleop_demos["policy"], teleop_demos["plan"]
    names = [pose for _, pose, _, _ in policy.config.segments]
    fk = jax.jit(jax.vmap(jax.vmap(expert.forward_kinematics)))
    tcp = np.asarray(fk(jnp.asarray(plan["plan_rad"][:, :, :5]))[0])
    segment_s = np.diff(plan["times_s"], axis=1)
    approach, pregrasp = 1 + names.index("approach"), 1 + names.index("pregrasp_open")
    overshoot, drop = 1 + names.index("overshoot"), 1 + names.index("drop_closed")
    for w in range(TELEOP_EPISODES):
        miss_m = np.linalg.norm(tcp[w, approach, :2] - tcp[w, pregrasp, :2])
        overshoot_m = np.linalg.norm(tcp[w, overshoot, :2] - tcp[w, drop, :2])
        if segment_s[w, pregrasp - 1] > 0:  # this episode corrects its approach
            assert 0.005 < miss_m < 0.03, miss_m
        else:
            assert miss_m < 1e-6
        if segment_s[w, drop - 1] > 0:
            assert 0.005 < overshoot_m < 0.035, overshoot_m
        else:
            assert overshoot_m < 1e-6
        # the careful descent: the last 1.5-2.5 cm down to the grasp go slower than the way down to them
        hover, grasp = 1 + names.index("hover_open"), 1 + names.index("grasp_open")
        hover_speed = (tcp[w, hover - 1, 2] - tcp[w, hover, 2]) / segment_s[w, hover - 1]
        careful_speed = (tcp[w, hover, 2] - tcp[w, grasp, 2]) / segment_s[w, grasp - 1]
        assert 0 < careful_speed < hover_speed, (careful_speed, hover_speed)


def test_scripted_preset_is_the_default_with_fixed_published_timing():
    assert ExpertConfig.scripted() == ExpertConfig() == ScriptedExpert().config
    np.testing.assert_allclose(ScriptedExpert().waypoint_times_s,
                               np.cumsum([0.0, 1.2, 0.8, 0.6, 0.8, 1.2, 0.6, 0.4, 1.5]), rtol=1e-6)
    assert ExpertConfig.scripted().fixed_timing and not ExpertConfig.teleop().fixed_timing
    with pytest.raises(ValueError, match="times_s"):
        ScriptedExpert(config=ExpertConfig.teleop()).waypoint_times_s  # noqa: B018


def test_bad_expert_config_is_refused_with_the_field_named():
    with pytest.raises(ValueError, match="speed_factor"):
        ExpertConfig(speed_factor=(1.2, 0.8))
    with pytest.raises(ValueError, match="correction_prob"):
        ExpertConfig(correction_prob=1.5)
    with pytest.raises(ValueError, match="timing.correct_s"):
        ExpertConfig(correction_prob=0.5)
    with pytest.raises(ValueError, match="profile"):
        ExpertConfig(profile="linear")
    with pytest.raises(ValueError, match="timing.home_s"):
        ExpertConfig(timing=expert.ExpertTiming(home_s=0.0))
