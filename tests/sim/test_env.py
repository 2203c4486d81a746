"""The SO-101 scene and the MJX env: kinematics, units, collision filter, conditions, pure reset/step, flags,
and the rendered top image."""

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from jaxact.features import CAMERA_TOP, CAMERA_WRIST, OBS_STATE, SO101_JOINT_NAMES
from jaxact.sim import env as env_lib
from jaxact.sim import so101
from jaxact.sim.env import EnvConfig, PickPlaceEnv
from jaxact.sim.evaluate import batched_env
from sim_cases import PHYSICS, RENDERED, expert_rendered_run


@pytest.fixture(scope="module")
def physics_env():
    return PickPlaceEnv(PHYSICS)


@pytest.fixture(scope="module")
def jitted():
    # jit(vmap(reset)) and jit(vmap(step)) of the physics env: the functions every rollout of jaxact.sim.evaluate
    # inlines, so the rollouts of this config traced later in the session reuse these traces.
    reset, step = batched_env(PHYSICS)
    return {"reset": reset, "step": step}


# --------------------------------------------------------------------------------------------- scene, units
def test_units_map_radians_to_lerobot_degrees_and_gripper_percent():
    q = np.array([0.5, -1.0, 0.25, 1.5, -2.0, so101.GRIPPER_CLOSED_RAD], np.float32)
    units = so101.radians_to_lerobot(q)
    np.testing.assert_allclose(units[:5], np.degrees(q[:5]), rtol=1e-6)
    assert units[5] == pytest.approx(0.0, abs=1e-4)  # closed = 0
    open_units = so101.radians_to_lerobot(np.r_[q[:5], so101.GRIPPER_OPEN_RAD].astype(np.float32))
    assert open_units[5] == pytest.approx(100.0, abs=1e-4)  # fully open = 100
    np.testing.assert_allclose(so101.lerobot_to_radians(units), q, atol=1e-6)
    # the mapping works on jax arrays too (it runs inside the jitted env)
    np.testing.assert_allclose(np.asarray(so101.radians_to_lerobot(jnp.asarray(q))), units, rtol=1e-6)
    assert so101.JOINT_NAMES == SO101_JOINT_NAMES


def test_scene_has_the_so101_chain_servos_and_objects():
    m = so101.load_model()
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    names = [m.joint(i).name for i in range(6)]
    assert names == list(SO101_JOINT_NAMES)
    # joint anchors / axes at q = 0 (world frame), as measured on the SO-101 model
    expected = {"shoulder_pan": ((0.0388, 0, 0.0624), (0, 0, -1)),
                "shoulder_lift": ((0.0692, -0.0183, 0.1166), (0, 1, 0)),
                "elbow_flex": ((0.0972, -0.0183, 0.2292), (0, 1, 0)),
                "wrist_flex": ((0.2321, -0.0183, 0.2344), (0, 1, 0)),
                "wrist_roll": ((0.2932, -0.0002, 0.2344), (-1, 0, 0)),
                "gripper": ((0.3166, 0.0176, 0.2555), (0, -0.9988, -0.0487))}
    for j, name in enumerate(names):
        np.testing.assert_allclose(d.xanchor[j], expected[name][0], atol=2e-4, err_msg=name)
        np.testing.assert_allclose(d.xaxis[j], expected[name][1], atol=2e-4, err_msg=name)
        np.testing.assert_allclose(m.jnt_range[j], so101.JOINT_RANGES_RAD[name])
        np.testing.assert_allclose(m.actuator_ctrlrange[j], so101.JOINT_RANGES_RAD[name])
    assert m.body_subtreemass[m.body("base").id] == pytest.approx(0.644, abs=1e-3)
    np.testing.assert_allclose(m.actuator_gainprm[:, 0], so101.SERVO_KP)
    np.testing.assert_allclose(m.actuator_biasprm[:, :3], np.tile([0, -so101.SERVO_KP, -so101.SERVO_KV], (6, 1)))
    np.testing.assert_allclose(m.actuator_forcerange[:5], np.tile([-2.94, 2.94], (5, 1)))
    np.testing.assert_allclose(m.actuator_forcerange[5], [-1.47, 1.47])  # LeRobot's 50% gripper torque limit
    assert m.opt.timestep == 0.005 and m.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    # fewer solver iterations buy no speed and drift (sim_fidelity.py); 8 line-search iterations track 20 to < 4 mm
    assert m.opt.iterations >= 10 and m.opt.ls_iterations >= 8
    np.testing.assert_allclose(m.geom("cube").size, [0.0127] * 3)
    assert [m.cam(i).name for i in range(m.ncam)] == ["top", "wrist"]
    # only primitives, so MJX and the ray caster handle every geom
    primitives = {int(t) for t in (mujoco.mjtGeom.mjGEOM_PLANE, mujoco.mjtGeom.mjGEOM_BOX,
                                   mujoco.mjtGeom.mjGEOM_SPHERE, mujoco.mjtGeom.mjGEOM_CAPSULE)}
    assert {int(t) for t in m.geom_type} <= primitives


def test_only_pads_touch_the_cube_and_the_cube_touches_table_and_bowl():
    m = so101.load_model()
    pairs = set()
    for i in range(m.ngeom):
        for j in range(i + 1, m.ngeom):
            if m.body_weldid[m.geom_bodyid[i]] == m.body_weldid[m.geom_bodyid[j]]:
                continue
            if (m.geom_contype[i] & m.geom_conaffinity[j]) or (m.geom_contype[j] & m.geom_conaffinity[i]):
                pairs.add(tuple(sorted((m.geom(i).name, m.geom(j).name))))
    kinds = set()
    for a, b in pairs:
        def kind(n):
            return ("pad" if "pad" in n else "tip" if "tip" in n else "bowl" if n.startswith("bowl") else n)
        kinds.add(tuple(sorted((kind(a), kind(b)))))
    assert kinds == {("cube", "pad"), ("cube", "tip"), ("cube", "table"), ("bowl", "cube"), ("table", "tip")}
    assert len(pairs) == 33  # 13 pad primitives + 12 walls + floor + table for the cube, 6 tips on the table


def _overlapping_box_pairs_during_expert_replay(condition, num_episodes, seed):
    """Most box-box candidate pairs with overlapping bounding spheres at once (MJX's ``max_geom_pairs`` broad
    phase ranks pairs by that distance), over C MuJoCo replays of the expert's open-loop actions."""
    from jaxact.sim import ScriptedExpert

    env, expert = PickPlaceEnv(EnvConfig(render=False, condition=condition)), ScriptedExpert()

    @jax.jit
    def actions_and_scenes(keys):
        state = jax.vmap(env.reset)(keys)

        def body(policy_state, _):
            action, policy_state = expert.step(None, policy_state, state.obs)  # uses only the first obs
            return policy_state, action

        _, actions = jax.lax.scan(body, expert.initial_state(num_episodes), None, length=env.config.episode_steps)
        return actions, state.data.qpos, state.model_fields["body_pos"]

    actions, qpos0, body_pos = map(np.asarray, actions_and_scenes(jax.random.split(jax.random.PRNGKey(seed),
                                                                                   num_episodes)))
    m = so101.load_model()
    d = mujoco.MjData(m)
    cube = m.geom("cube").id
    boxes = [g for g in range(m.ngeom) if g != cube and m.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX
             and (m.geom_contype[g] & m.geom_conaffinity[cube] or m.geom_conaffinity[g] & m.geom_contype[cube])]
    worst, placed = 0, 0
    for w in range(num_episodes):
        m.body_pos[:] = body_pos[w]
        mujoco.mj_resetData(m, d)
        d.qpos[:] = qpos0[w]
        for action in actions[:, w]:
            d.ctrl[:] = so101.lerobot_to_radians(action.astype(np.float64))
            for _ in range(env.config.substeps):
                mujoco.mj_step(m, d)
                gap = (np.linalg.norm(d.geom_xpos[boxes] - d.geom_xpos[cube], axis=1)
                       - m.geom_rbound[boxes] - m.geom_rbound[cube])
                worst = max(worst, int((gap <= 0).sum()))
        placed += np.linalg.norm(d.geom_xpos[cube, :2] - body_pos[w, m.body("bowl").id, :2]) < so101.BOWL_INNER_RADIUS_M
    return len(boxes), worst, placed


def test_mjx_broad_phase_keeps_every_box_pair_that_can_touch_during_a_pick_and_place():
    # MJX reserves contacts for only MAX_GEOM_PAIRS of the cube's box-box pairs, which is exact while no more
    # of them overlap at once; C MuJoCo replays of the expert (grasp, carry, drop into the bowl) stay below it.
    num_boxes, worst, placed = _overlapping_box_pairs_during_expert_replay("position_shift", 3, seed=7)
    assert num_boxes == 19  # 6 gripper pads + 12 bowl walls + the bowl floor
    assert placed >= 2  # the replays do reach the contact-rich phases
    assert 4 <= worst <= so101.MAX_GEOM_PAIRS - 2
    data = mjx.make_data(mjx.put_model(so101.load_model(), impl="jax"))
    # 8 box-box pairs x 4 + cube-table 4 + 6 tips x 2 + the pad capsule 2 contact slots (94 without the limit)
    assert data._impl.contact.dist.shape == (50,)


# --------------------------------------------------------------------------------------------- conditions
def _polar(xy):
    rel = np.asarray(xy) - np.asarray(so101.PAN_AXIS_XY_M)
    return np.hypot(rel[..., 0], rel[..., 1]), np.arctan2(rel[..., 1], rel[..., 0])


def _inside(r, az, r_range, az_range):
    return (r >= r_range[0] - 1e-6) & (r <= r_range[1] + 1e-6) & (az >= az_range[0] - 1e-6) & (az <= az_range[1] + 1e-6)


@functools.lru_cache(maxsize=None)
def _scene_sampler(condition):
    env = PickPlaceEnv(EnvConfig(render=False, condition=condition))
    return env, jax.jit(jax.vmap(env.sample_scene))


def _scenes(condition, n=64, seed=0):
    env, sample = _scene_sampler(condition)
    cube, fields = sample(jax.random.split(jax.random.PRNGKey(seed), n))
    return env, np.asarray(cube), jax.tree_util.tree_map(np.asarray, fields)


def test_in_distribution_places_cube_and_bowl_in_the_training_ranges_seedably():
    env, cube, fields = _scenes("in_distribution")
    r, az = _polar(cube[:, :2])
    assert _inside(r, az, env_lib.CUBE_RADIUS_M, env_lib.CUBE_AZIMUTH_RAD).all()
    yaw = 2 * np.arctan2(cube[:, 6], cube[:, 3])
    assert (np.abs(yaw) <= math.pi / 4 + 1e-6).all() and yaw.std() > 0.2
    bowl = fields["body_pos"][:, env.bowl_body, :2]
    r_b, az_b = _polar(bowl)
    assert _inside(r_b, az_b, env_lib.BOWL_RADIUS_M, env_lib.BOWL_AZIMUTH_RAD).all()
    assert np.linalg.norm(cube[:, :2] - bowl, axis=1).min() > 0.08  # the cube never starts against the bowl
    # nothing else changes in distribution
    for name in ("cam_pos", "cam_quat", "light_dir", "light_diffuse", "geom_rgba"):
        default = getattr(env.mj_model, name).astype(np.float32)
        np.testing.assert_array_equal(fields[name], np.broadcast_to(default, fields[name].shape), err_msg=name)
    assert (fields["body_pos"][:, env.distractor_bodies, 2] == so101.HIDDEN_Z_M).all()
    # seedable: the same keys give the same scenes, other keys others
    _, cube_again, _ = _scenes("in_distribution")
    np.testing.assert_array_equal(cube, cube_again)
    _, cube_other, _ = _scenes("in_distribution", seed=1)
    assert not np.allclose(cube, cube_other)


def test_position_shift_puts_cube_and_bowl_outside_the_training_ranges():
    env, cube, fields = _scenes("position_shift")
    r, az = _polar(cube[:, :2])
    assert not _inside(r, az, env_lib.CUBE_RADIUS_M, env_lib.CUBE_AZIMUTH_RAD).any()
    r_b, az_b = _polar(fields["body_pos"][:, env.bowl_body, :2])
    assert not _inside(r_b, az_b, env_lib.BOWL_RADIUS_M, env_lib.BOWL_AZIMUTH_RAD).any()
    assert (r >= 0.12 - 1e-6).all() and (r <= 0.26 + 1e-6).all()  # still within the top-down workspace


def test_lighting_distractors_and_camera_shift_change_their_model_fields():
    env, cube, lit = _scenes("lighting")
    default_dir = env.mj_model.light_dir[0]
    assert (np.linalg.norm(lit["light_dir"][:, 0] - default_dir, axis=1) > 1e-3).mean() > 0.9
    assert lit["light_diffuse"][:, 0].std() > 0.05 and (lit["light_diffuse"] <= 1).all()
    assert (lit["light_dir"][:, 0, 2] < 0).all()  # light always comes from above

    env, cube, dis = _scenes("distractors")
    placed = dis["body_pos"][:, env.distractor_bodies]  # (N, 3 distractors, 3)
    on_table = placed[..., 2] == 0.0
    assert on_table.mean() > 0.9
    bowl = dis["body_pos"][:, env.bowl_body, :2]
    dist_cube = np.linalg.norm(placed[..., :2] - cube[:, None, :2], axis=-1)
    dist_bowl = np.linalg.norm(placed[..., :2] - bowl[:, None], axis=-1)
    assert (dist_cube[on_table] > 0.07).all() and (dist_bowl[on_table] > 0.10).all()
    assert dis["geom_rgba"][:, env.distractor_geoms, :3].std(axis=0).min() > 0.1  # colours vary per world

    env, _, cam = _scenes("camera_shift")
    top = env.camera_ids["top"]
    shift = cam["cam_pos"][:, top] - env.mj_model.cam_pos[top]
    assert (np.abs(shift) <= 0.04 + 1e-6).all() and np.abs(shift).max() > 0.02
    angle = 2 * np.degrees(np.arccos(np.clip(np.abs(cam["cam_quat"][:, top] @ env.mj_model.cam_quat[top]), 0, 1)))
    assert angle.max() <= 8.0 + 1e-3 and angle.max() > 3.0


def _light(fields):
    """(tilt from straight down in degrees, diffuse RGB, ambient) of the scene light of each world."""
    direction = fields["light_dir"][:, 0]
    tilt = np.degrees(np.arccos(-direction[:, 2] / np.linalg.norm(direction, axis=1)))
    return tilt, fields["light_diffuse"][:, 0], fields["light_ambient"][:, 0]


def test_study_preset_varies_the_light_in_distribution_within_its_ranges():
    study = EnvConfig.study()
    assert study.top_size_hw == study.wrist_size_hw == (240, 320) and study.render
    assert study.episode_steps == 500 and study.control_hz == 10.0
    assert study.lighting == env_lib.STUDY_LIGHTING and EnvConfig().lighting is None
    ranges = env_lib.STUDY_LIGHTING
    env = PickPlaceEnv(dataclasses.replace(study, render=False))
    cube, fields = jax.tree_util.tree_map(np.asarray, jax.jit(jax.vmap(env.sample_scene))(
        jax.random.split(jax.random.PRNGKey(0), 64)))
    tilt, diffuse, ambient = _light(fields)
    assert (tilt <= ranges.tilt_deg[1] + 1e-3).all() and tilt.max() > 0.8 * ranges.tilt_deg[1]
    lo, hi = ranges.intensity[0] * ranges.tint[0], ranges.intensity[1] * ranges.tint[1]
    assert (diffuse >= lo - 1e-6).all() and (diffuse <= hi + 1e-6).all() and diffuse.std() > 0.05
    assert (ambient >= ranges.ambient[0] - 1e-6).all() and (ambient <= ranges.ambient[1] + 1e-6).all()
    assert (ambient[:, 0] == ambient[:, 1]).all() and ambient.std() > 0.02  # a grey ambient, varied
    # the cube and the bowl in the training ranges, nothing else changes
    r, az = _polar(cube[:, :2])
    assert _inside(r, az, env_lib.CUBE_RADIUS_M, env_lib.CUBE_AZIMUTH_RAD).all()
    r_b, az_b = _polar(fields["body_pos"][:, env.bowl_body, :2])
    assert _inside(r_b, az_b, env_lib.BOWL_RADIUS_M, env_lib.BOWL_AZIMUTH_RAD).all()
    for name in ("cam_pos", "cam_quat", "geom_rgba"):
        default = getattr(env.mj_model, name).astype(np.float32)
        np.testing.assert_array_equal(fields[name], np.broadcast_to(default, fields[name].shape), err_msg=name)
    # the cube and the bowl are drawn as in the default preset: same keys, same places
    _, default_cube, default_fields = _scenes("in_distribution")
    np.testing.assert_array_equal(cube, default_cube)
    np.testing.assert_array_equal(fields["body_pos"], default_fields["body_pos"])


def test_the_lighting_condition_is_wider_than_the_study_light():
    shift = dataclasses.replace(EnvConfig.study(), render=False, condition="lighting")
    env = PickPlaceEnv(shift)
    _, fields = jax.tree_util.tree_map(np.asarray, jax.jit(jax.vmap(env.sample_scene))(
        jax.random.split(jax.random.PRNGKey(0), 64)))
    tilt, diffuse, ambient = _light(fields)
    assert tilt.max() > env_lib.STUDY_LIGHTING.tilt_deg[1] + 5 and tilt.max() <= env_lib.LIGHTING_SHIFT.tilt_deg[1]
    assert diffuse.min() < env_lib.STUDY_LIGHTING.intensity[0] * env_lib.STUDY_LIGHTING.tint[0]
    assert ambient.max() > env_lib.STUDY_LIGHTING.ambient[1]
    # under the lighting condition both presets draw the same shifted light
    _, _, lit = _scenes("lighting")
    for name in ("light_dir", "light_diffuse", "light_ambient"):
        np.testing.assert_array_equal(fields[name], lit[name], err_msg=name)


def test_bad_config_is_refused_with_the_field_named():
    with pytest.raises(ValueError, match="condition.*in_distribution"):
        EnvConfig(condition="sunny")
    with pytest.raises(ValueError, match="control_hz"):
        EnvConfig(control_hz=7.0)  # 1/7 s is not a whole number of 5 ms steps
    with pytest.raises(ValueError, match="top_size_hw"):
        EnvConfig(top_size_hw=(0, 64))
    with pytest.raises(ValueError, match="LightingRanges.intensity"):
        env_lib.LightingRanges(intensity=(0.9, 0.5))
    with pytest.raises(ValueError, match="LightingRanges.tilt_deg"):
        env_lib.LightingRanges(tilt_deg=(0.0, 95.0))


# ------------------------------------------------------------------------------------------ reset and step
def test_reset_and_step_are_pure_and_holding_home_keeps_the_scene_still(physics_env, jitted):
    keys = jax.random.split(jax.random.PRNGKey(3), 2)
    state = jitted["reset"](keys)
    again = jitted["reset"](keys)
    for a, b in zip(jax.tree_util.tree_leaves(state), jax.tree_util.tree_leaves(again)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    obs = state.obs
    assert obs[OBS_STATE].dtype == jnp.float32 and obs[OBS_STATE].shape == (2, 6)
    np.testing.assert_allclose(obs[OBS_STATE], np.tile(so101.HOME_LEROBOT, (2, 1)), atol=1e-3)
    assert CAMERA_TOP not in obs  # physics-only env
    hold = jnp.tile(jnp.asarray(so101.HOME_LEROBOT), (2, 1))
    s1 = jitted["step"](state, hold)
    s1_again = jitted["step"](state, hold)
    np.testing.assert_array_equal(np.asarray(s1.data.qpos), np.asarray(s1_again.data.qpos))
    for _ in range(2):
        s1 = jitted["step"](s1, hold)
    assert s1.step_count.tolist() == [3, 3]
    np.testing.assert_allclose(s1.obs[OBS_STATE], hold, atol=0.5)  # within half a degree / half a percent
    np.testing.assert_allclose(s1.obs[env_lib.CUBE_POS], obs[env_lib.CUBE_POS], atol=1e-3)
    assert not np.asarray(s1.picked).any() and not np.asarray(s1.placed).any()
    # a non-finite action holds the previous goal instead of poisoning the physics
    bad = hold.at[:, 1].set(jnp.nan)
    s2 = jitted["step"](s1, bad)
    assert np.isfinite(np.asarray(s2.data.qpos)).all()
    np.testing.assert_allclose(s2.data.ctrl, s1.data.ctrl)


def test_place_and_return_home_latch_only_after_a_pick(physics_env, jitted):
    state = jitted["reset"](jax.random.split(jax.random.PRNGKey(4), 2))
    bowl = np.asarray(state.obs[env_lib.BOWL_POS])
    qpos = np.asarray(state.data.qpos).copy()
    adr = physics_env.cube_qpos_adr
    qpos[:, adr:adr + 3] = np.c_[bowl[:, :2], np.full(2, 0.0187)]  # resting on the bowl floor, arm at home
    data = state.data.replace(qpos=jnp.asarray(qpos))
    state = state.replace(data=data, picked=jnp.array([False, True]))
    hold = jnp.tile(jnp.asarray(so101.HOME_LEROBOT), (2, 1))
    after = jitted["step"](state, hold)
    assert after.placed.tolist() == [False, True]  # world 0 never picked the cube
    assert after.returned_home.tolist() == [False, True]
    assert after.picked.tolist() == [False, True]  # latched, not recomputed


@pytest.fixture(scope="module")
def signals(physics_env):
    """jitted (arm qpos (6,) rad, cube xyz, bowl xyz) -> (lifted, in_bowl, at_home) through MJX kinematics."""
    env = physics_env
    m = env.mjx_model

    @jax.jit
    def fn(arm_qpos_rad, cube_xyz, bowl_xyz):
        qpos = jnp.asarray(env.mj_model.qpos0, jnp.float32).at[env.arm_qpos_adr].set(arm_qpos_rad)
        qpos = qpos.at[env.cube_qpos_adr:env.cube_qpos_adr + 3].set(cube_xyz)
        data = mjx.kinematics(m, mjx.make_data(m).replace(qpos=qpos))
        return env.success_signals(data, bowl_xyz)

    def call(arm_qpos_rad, cube_xyz, bowl_xyz):
        out = fn(jnp.asarray(arm_qpos_rad, jnp.float32), jnp.asarray(cube_xyz, jnp.float32),
                 jnp.asarray(bowl_xyz, jnp.float32))
        return [bool(x) for x in out]

    return call


def test_success_flags_fire_exactly_when_the_cube_is_lifted_or_inside_the_bowl(physics_env, signals):
    env = physics_env
    reach = np.array([0.0, -1.74, 1.69, 0.7, 0.0, 0.0], np.float32)  # TCP about 5.6 cm above the table
    m, d = env.mj_model, mujoco.MjData(env.mj_model)
    d.qpos[env.arm_qpos_adr] = reach
    mujoco.mj_forward(m, d)
    tcp = d.site("tcp").xpos.copy()
    far_bowl = (0.2, -0.3, 0.0)
    half, lift = so101.CUBE_HALF_SIZE_M, env_lib.LIFT_HEIGHT_M
    just_above = lift + half + 0.001
    just_below = lift + half - 0.001
    assert signals(reach, (tcp[0], tcp[1], just_above), far_bowl)[0] is True
    assert signals(reach, (tcp[0], tcp[1], just_below), far_bowl)[0] is False
    assert signals(reach, (tcp[0] + 0.06, tcp[1], just_above), far_bowl)[0] is False  # not held
    bowl = np.array([0.22, -0.1, 0.0])
    inside = signals(so101.HOME_QPOS_RAD, (bowl[0], bowl[1], 0.0187), bowl)
    assert inside[1] is True and inside[2] is True  # and the arm is at home
    r_in, r_out = env_lib.IN_BOWL_RADIUS_M - 0.001, env_lib.IN_BOWL_RADIUS_M + 0.001
    assert signals(so101.HOME_QPOS_RAD, (bowl[0] + r_in, bowl[1], 0.0187), bowl)[1] is True
    assert signals(so101.HOME_QPOS_RAD, (bowl[0], bowl[1] - r_out, 0.0187), bowl)[1] is False
    assert signals(so101.HOME_QPOS_RAD, (bowl[0], bowl[1], env_lib.IN_BOWL_HEIGHT_M + 0.001), bowl)[1] is False
    off_home = so101.HOME_QPOS_RAD.copy()
    off_home[2] += math.radians(env_lib.HOME_TOLERANCE_DEG + 1)
    assert signals(off_home, (bowl[0], bowl[1], 0.0187), bowl)[2] is False
    near_home = so101.HOME_QPOS_RAD.copy()
    near_home[2] += math.radians(env_lib.HOME_TOLERANCE_DEG - 1)
    assert signals(near_home, (bowl[0], bowl[1], 0.0187), bowl)[2] is True


# ------------------------------------------------------------------------------------------------ images
def _project_top(cam_pos, fovy_deg, height, width, point):
    """Pixel (row, col) of a world point in the fixed top camera (looks down, image up = +x, right = -y)."""
    depth = cam_pos[2] - point[2]
    focal = (height / 2) / math.tan(math.radians(fovy_deg) / 2)
    row = height / 2 - (point[0] - cam_pos[0]) / depth * focal
    col = width / 2 - (point[1] - cam_pos[1]) / depth * focal
    return row - 0.5, col - 0.5  # pixel centres


def test_the_cube_is_visible_in_the_top_image_where_it_is():
    result = expert_rendered_run()
    top = result.frames[CAMERA_TOP]  # (V, T+1, H, W, 3)
    height, width = RENDERED.top_size_hw
    assert top.dtype == np.uint8 and top.shape[2:] == (height, width, 3)
    assert result.frames[CAMERA_WRIST].shape[2:] == (*RENDERED.wrist_size_hw, 3)
    m = so101.load_model()
    centroids = []
    for v, row in enumerate(result.episodes):
        image = top[v, 0].astype(int)
        red = (image[..., 0] > 140) & (image[..., 1] < 70) & (image[..., 2] < 70)
        assert red.sum() >= 3, f"episode {v}: no red cube pixels in the top image"
        rows, cols = np.nonzero(red)
        cube_top = (row["cube_x_m"], row["cube_y_m"], 2 * so101.CUBE_HALF_SIZE_M)
        expected = _project_top(m.cam_pos[0], m.cam_fovy[0], height, width, cube_top)
        assert abs(rows.mean() - expected[0]) < 1.5 and abs(cols.mean() - expected[1]) < 1.5, (v, expected)
        centroids.append((rows.mean(), cols.mean()))
    assert np.linalg.norm(np.subtract(*centroids)) > 1.0  # two episodes, two cube positions, two places
