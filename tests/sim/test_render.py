"""The pure-JAX ray-casting renderer against MuJoCo's own ray casts, pinhole projection and mujoco.Renderer.

Scenes are small MJCF strings; images are tiny so the whole module runs in seconds on two CPU cores. The
mujoco.Renderer references (segmentation images made with OpenGL) are committed in
``tests/sim/fixtures/render_fixtures.npz`` by ``tests/sim/fixtures/make_render_fixtures.py``.
"""

from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from jaxact.sim import render
from jaxact.sim.render import Light, RenderError, RenderScene

FIXTURES = Path(__file__).parent / "fixtures" / "render_fixtures.npz"

# Lighting that makes colours predictable: only ambient + a headlight (Lambert factor 1 where the surface faces
# the camera), no specular.
FLAT_LIGHT = Light.directional((0.0, 0.0, -1.0), diffuse=(0.0, 0.0, 0.0), specular=(0.0, 0.0, 0.0),
                               ambient=(0.25, 0.25, 0.25), headlight_diffuse=(0.75, 0.75, 0.75))


def _model(body: str, extra: str = "") -> tuple[mujoco.MjModel, mujoco.MjData]:
    model = mujoco.MjModel.from_xml_string(f"<mujoco>{extra}<worldbody>{body}</worldbody></mujoco>")
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    return model, data


_render_camera = jax.jit(render.render_camera, static_argnames=("height", "width", "shadows"))


def _render(model, data, camera, height, width, light=FLAT_LIGHT, shadows=False, scene=None, geom_rgba=None):
    scene = RenderScene.from_model(model) if scene is None else scene
    cam = model.camera(camera).id
    return np.asarray(_render_camera(scene, data.geom_xpos, data.geom_xmat, data.cam_xpos[cam],
                                           data.cam_xmat[cam], fovy_deg=model.cam_fovy[cam], height=height,
                                           width=width, light=light, shadows=shadows, geom_rgba=geom_rgba))


def _pinhole(model, data, camera, point, height, width):
    """(row, col) in continuous pixel units (0 = top/left image edge) of a world point, by hand."""
    cam = model.camera(camera).id
    local = data.cam_xmat[cam].reshape(3, 3).T @ (np.asarray(point) - data.cam_xpos[cam])
    focal_px = (height / 2) / np.tan(np.deg2rad(model.cam_fovy[cam]) / 2)
    return height / 2 - focal_px * local[1] / -local[2], width / 2 + focal_px * local[0] / -local[2]


# ------------------------------------------------------------------------------------- ray-geom intersection

_PRIMITIVES = {
    "sphere": ['type="sphere" size="0.11"', 'type="sphere" size="0.05"', 'type="sphere" size="0.08"'],
    "capsule": ['type="capsule" size="0.05 0.12"', 'type="capsule" size="0.08 0.03"', 'type="capsule" size="0.03 0.1"'],
    "ellipsoid": ['type="ellipsoid" size="0.05 0.12 0.08"', 'type="ellipsoid" size="0.1 0.03 0.06"',
                  'type="ellipsoid" size="0.04 0.04 0.12"'],
    "cylinder": ['type="cylinder" size="0.06 0.1"', 'type="cylinder" size="0.1 0.02"',
                 'type="cylinder" size="0.03 0.12"'],
    "box": ['type="box" size="0.05 0.1 0.08"', 'type="box" size="0.12 0.02 0.05"', 'type="box" size="0.04 0.04 0.04"'],
    "plane": ['type="plane" size="0.15 0.1 0.01"', 'type="plane" size="0.08 0.2 0.01"', 'type="plane" size="0 0 0.01"'],
}


@pytest.mark.parametrize("geom_type", sorted(_PRIMITIVES))
def test_ray_distances_and_normals_match_mj_ray(geom_type):
    rng = np.random.default_rng(sum(map(ord, geom_type)))
    geoms = []
    for i, attrs in enumerate(_PRIMITIVES[geom_type]):
        pos = rng.uniform(-0.15, 0.15, 3)
        if geom_type == "plane" and i == 2:
            pos = np.array([0.0, 0.0, -0.35])  # the infinite plane sits under the others
        quat = rng.normal(size=4)
        quat /= np.linalg.norm(quat)
        geoms.append(f'<geom name="g{i}" {attrs} pos="{" ".join(map(str, pos))}" quat="{" ".join(map(str, quat))}"/>')
    model, data = _model("".join(geoms))
    scene = RenderScene.from_model(model)

    num_rays = 400
    origins = rng.normal(size=(num_rays, 3))
    origins = 0.9 * origins / np.linalg.norm(origins, axis=1, keepdims=True)  # outside every geom
    targets = data.geom_xpos[rng.integers(0, model.ngeom, num_rays)] + rng.uniform(-0.12, 0.12, (num_rays, 3))
    directions = (targets - origins) / np.linalg.norm(targets - origins, axis=1, keepdims=True)
    hits = jax.jit(render.cast_rays)(scene, data.geom_xpos, data.geom_xmat, origins, directions)
    distance, geom_id, normal = (np.asarray(x) for x in hits)

    ref_distance, ref_id, ref_normal = np.full(num_rays, np.inf), np.full(num_rays, -1), np.zeros((num_rays, 3))
    for r in range(num_rays):
        gid, nrm = np.zeros(1, np.int32), np.zeros(3)
        x = mujoco.mj_ray(model, data, origins[r], directions[r], None, 1, -1, gid, nrm)
        if x >= 0:
            ref_distance[r], ref_id[r], ref_normal[r] = x, gid[0], nrm

    both = np.isfinite(distance) & np.isfinite(ref_distance)
    assert both.sum() > num_rays // 3, "too few hits for a meaningful comparison"
    # hit/miss and which geom agree except for rare grazing rays
    assert np.mean(np.isfinite(distance) == np.isfinite(ref_distance)) >= 0.99
    assert np.mean(geom_id[both] == ref_id[both]) >= 0.99
    same = both & (geom_id == ref_id)
    np.testing.assert_allclose(distance[same], ref_distance[same], atol=1e-4)
    # MuJoCo's normals, up to a sign convention for planes/back faces: compare |cos|
    cos = np.abs(np.sum(normal[same] * ref_normal[same], axis=1))
    assert np.quantile(cos, 0.01) > 0.999, cos.min()
    assert np.all(np.isinf(distance[~np.isfinite(distance)]))
    assert np.all(geom_id[~np.isfinite(distance)] == -1)


def test_axis_aligned_rays_with_exactly_zero_components():
    # straight-down rays onto upright geoms: the slab/cylinder code sees ray components that are exactly 0
    model, data = _model('<geom type="box" size="0.05 0.04 0.03" pos="0 0 0.03"/>'
                         '<geom type="cylinder" size="0.04 0.05" pos="0.3 0 0.05"/>'
                         '<geom type="capsule" size="0.03 0.05" pos="0.6 0 0.08"/>'
                         '<geom type="plane" size="0 0 1"/>')
    xs = np.array([0.0, 0.049, 0.051, 0.3, 0.339, 0.341, 0.6, 0.629, 0.631])
    origins = np.stack([xs, np.zeros_like(xs), np.ones_like(xs)], axis=1)
    directions = np.tile([0.0, 0.0, -1.0], (len(xs), 1))
    hits = render.cast_rays(RenderScene.from_model(model), data.geom_xpos, data.geom_xmat, origins, directions)
    capsule_top = lambda x: 0.13 + np.sqrt(0.03 ** 2 - (x - 0.6) ** 2)  # noqa: E731
    expected = [1 - 0.06, 1 - 0.06, 1.0, 1 - 0.1, 1 - 0.1, 1.0, 1 - capsule_top(0.6), 1 - capsule_top(0.629), 1.0]
    np.testing.assert_allclose(np.asarray(hits.distance), expected, atol=1e-5)
    np.testing.assert_array_equal(np.asarray(hits.geom_id), [0, 0, 3, 1, 1, 3, 2, 2, 3])
    np.testing.assert_allclose(np.asarray(hits.normal)[[0, 3, 6, 2]], np.tile([0.0, 0.0, 1.0], (4, 1)), atol=1e-6)


# ------------------------------------------------------------------------------------- camera conventions


def test_sphere_appears_where_the_pinhole_projection_says_with_its_colour():
    height, width = 48, 64
    model, data = _model('<geom type="sphere" size="0.05" pos="0.12 0.05 0.02" rgba="0.8 0.4 0.2 1"/>'
                         '<camera name="cam" pos="0.3 -0.6 0.4" xyaxes="0.9 0.3 0 -0.1 0.3 0.9" fovy="50"/>')
    image = _render(model, data, "cam", height, width).astype(int)
    mask = image.sum(-1) > 0  # background is black
    rows, cols = np.nonzero(mask)
    row, col = _pinhole(model, data, "cam", data.geom_xpos[0], height, width)
    assert abs(rows.mean() + 0.5 - row) < 0.5 and abs(cols.mean() + 0.5 - col) < 0.5
    # apparent radius: focal * r / sqrt(dist^2 - r^2) pixels
    dist = np.linalg.norm(data.geom_xpos[0] - data.cam_xpos[0])
    focal_px = (height / 2) / np.tan(np.deg2rad(50) / 2)
    radius_px = focal_px * 0.05 / np.sqrt(dist ** 2 - 0.05 ** 2)
    assert abs(np.sqrt(mask.sum() / np.pi) - radius_px) < 0.5
    # the pixel facing the camera: ambient 0.25 + headlight 0.75 * ~1 -> the full base colour
    np.testing.assert_allclose(image[int(row), int(col)], [204, 102, 51], atol=2)


def test_supersampling_averages_the_sub_pixel_grid():
    model, data = _model('<geom type="sphere" size="0.05" pos="0.02 0.01 0" rgba="0.8 0.4 0.2 1"/>'
                         '<camera name="cam" pos="0 0 0.5" fovy="40"/>')
    unlit = Light.directional(diffuse=(0.0, 0.0, 0.0), specular=(0.0, 0.0, 0.0), ambient=(1.0, 1.0, 1.0))
    scene = RenderScene.from_model(model)
    smooth = np.asarray(jax.jit(lambda: render.render_camera(
        scene, data.geom_xpos, data.geom_xmat, data.cam_xpos[0], data.cam_xmat[0], fovy_deg=40.0, height=12,
        width=16, light=unlit, shadows=False, supersample=2))())
    fine = _render(model, data, "cam", 24, 32, light=unlit).astype(float)
    assert len(np.unique(fine.reshape(-1, 3), axis=0)) == 2  # sphere colour or background, nothing between
    block_mean = fine.reshape(12, 2, 16, 2, 3).mean(axis=(1, 3))
    np.testing.assert_allclose(smooth, block_mean, atol=1.0)  # block means of the fine image (+- rounding)
    assert len(np.unique(smooth.reshape(-1, 3), axis=0)) > 2  # partly covered edge pixels


def test_image_orientation_top_left_is_camera_up_left():
    # camera looks down -z of its frame: +x right, +y up in the image
    model, data = _model('<geom type="sphere" size="0.03" pos="-0.2 0.15 0" rgba="1 0 0 1"/>'
                         '<geom type="sphere" size="0.03" pos="0.2 -0.15 0" rgba="0 0 1 1"/>'
                         '<camera name="cam" pos="0 0 1" fovy="45"/>')
    image = _render(model, data, "cam", 32, 40)
    red_rows, red_cols = np.nonzero(image[..., 0] > 0)
    blue_rows, blue_cols = np.nonzero(image[..., 2] > 0)
    assert red_rows.mean() < 16 and red_cols.mean() < 20  # upper left
    assert blue_rows.mean() > 16 and blue_cols.mean() > 20  # lower right


@pytest.mark.parametrize("camera", ["oblique", "top"])
def test_geometry_matches_mujoco_renderer_segmentation(camera):
    fixtures = np.load(FIXTURES)
    model = mujoco.MjModel.from_xml_string(str(fixtures["xml"]))
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    height, width = int(fixtures["height"]), int(fixtures["width"])
    scene = RenderScene.from_model(model)
    assert model.geom("hidden").id not in scene.geom_ids  # group 3 is not drawn, as in MuJoCo's default
    cam = model.camera(camera).id
    rays = render.camera_rays(data.cam_xmat[cam], model.cam_fovy[cam], height, width)
    hits = render.cast_rays(scene, data.geom_xpos, data.geom_xmat, data.cam_xpos[cam], rays, tmin=scene.znear_m)
    geom_id = np.asarray(hits.geom_id).reshape(height, width)
    reference = fixtures[f"mujoco_seg_{camera}"]
    assert set(np.unique(reference)) == set(np.unique(geom_id))
    assert np.mean(geom_id == reference) >= 0.995  # measured 0.9990 / 0.9993: silhouette pixels only


def test_plane_textures_map_as_in_mujoco_renderer():
    fixtures = np.load(FIXTURES)
    model = mujoco.MjModel.from_xml_string(str(fixtures["texture_xml"]))
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    height, width = int(fixtures["height"]), int(fixtures["width"])
    light = Light.from_model(model)  # no model light: MuJoCo's headlight only (ambient 1 here)
    assert light.num_lights == 0
    image = _render(model, data, "top", height, width, light=light).astype(int)
    reference = fixtures["mujoco_rgb_texture_top"].astype(int)
    # away from edges (where OpenGL filters and multisamples) the texels agree
    padded = np.pad(reference, ((1, 1), (1, 1), (0, 0)), mode="edge")
    windows = np.stack([padded[i:i + height, j:j + width] for i in range(3) for j in range(3)])
    interior = np.all(np.abs(windows - reference).max(-1) <= 3, axis=0)
    assert interior.mean() > 0.45  # measured 0.52
    assert np.abs(image - reference).max(-1)[interior].max() <= 3
    assert len(np.unique(reference[interior], axis=0)) >= 3  # both checker colours and the background


# ------------------------------------------------------------------------------------- visibility and shading


def test_nearer_geom_wins_whatever_the_definition_order():
    for order in (0, 1):
        near = '<geom type="box" size="0.06 0.06 0.06" pos="0 0 0.3" rgba="0 1 0 1"/>'
        far = '<geom type="sphere" size="0.2" pos="0 0 0" rgba="1 0 0 1"/>'
        body = (near + far if order else far + near) + '<camera name="cam" pos="0 0 1" fovy="40"/>'
        model, data = _model(body)
        image = _render(model, data, "cam", 24, 24)
        centre = image[10:14, 10:14].reshape(-1, 3)
        assert np.all(centre[:, 1] > 0) and np.all(centre[:, 0] == 0)  # the box in front
        assert np.any((image[..., 0] > 0) & (image[..., 1] == 0))  # the sphere shows around it


def test_shadows_darken_exactly_the_pixels_under_the_occluder():
    radius, centre = 0.08, np.array([0.05, 0.0, 0.2])
    model, data = _model(f'<geom type="plane" size="0 0 1" rgba="0.8 0.8 0.8 1"/>'
                         f'<geom type="sphere" size="{radius}" pos="{" ".join(map(str, centre))}" rgba="1 0 0 1"/>'
                         '<camera name="cam" pos="0.6 -0.6 0.7" xyaxes="1 1 0 -0.5 0.5 1" fovy="45"/>')
    light = Light.directional((0.0, 0.0, -1.0), diffuse=(0.6, 0.6, 0.6), specular=(0.0, 0.0, 0.0),
                              ambient=(0.2, 0.2, 0.2))
    height, width = 40, 40
    lit = _render(model, data, "cam", height, width, light=light, shadows=False)
    shadowed = _render(model, data, "cam", height, width, light=light, shadows=True)
    scene = RenderScene.from_model(model)
    rays = np.asarray(render.camera_rays(data.cam_xmat[0], model.cam_fovy[0], height, width))
    hits = render.cast_rays(scene, data.geom_xpos, data.geom_xmat, data.cam_xpos[0], rays)
    on_floor = (np.asarray(hits.geom_id) == 0).reshape(height, width)
    points = data.cam_xpos[0] + np.asarray(hits.distance)[:, None] * rays
    horizontal = np.linalg.norm(points[:, :2] - centre[:2], axis=1).reshape(height, width)
    # light from straight above: a floor point is in shadow iff the sphere is straight above it
    surely_in = on_floor & (horizontal < radius - 0.005)
    surely_out = on_floor & (horizontal > radius + 0.005)
    assert surely_in.sum() > 10 and surely_out.sum() > 100
    floor_lit, floor_dark = round(0.8 * 0.8 * 255), round(0.8 * 0.2 * 255)
    assert np.all(lit[on_floor] == floor_lit)
    assert np.all(shadowed[surely_in] == floor_dark)
    assert np.all(shadowed[surely_out] == floor_lit)
    assert np.array_equal(shadowed[~on_floor], lit[~on_floor])  # the sphere's lit side is not self-shadowed


def test_point_light_lambert_and_checker_texture():
    # a point light right above a floor point lights it at normal incidence; a checker texture alternates
    extra = ('<asset><texture name="grid" type="2d" builtin="checker" rgb1="1 1 1" rgb2="0 0 0" width="8" '
             'height="8"/><material name="grid" texture="grid" texrepeat="1 1" texuniform="false"/></asset>')
    model, data = _model('<geom type="plane" size="0.5 0.5 0.1" material="grid"/>'
                         '<camera name="cam" pos="0 0 1" fovy="60"/>', extra)
    light = Light.point((0.0, 0.0, 0.5), diffuse=(0.5, 0.5, 0.5), specular=(0.0, 0.0, 0.0), ambient=(0.1, 0.1, 0.1))
    image = _render(model, data, "cam", 32, 32, light=light).astype(int)
    # one texture spans the plane: four squares, top-left (x < 0, y > 0) takes rgb1 as in mujoco.Renderer
    top_left, top_right = image[12, 12, 0], image[12, 19, 0]
    assert top_right == round(0.1 * 0 * 255) and top_left > 0
    # brighter straight under the light than near the plane's corner (cosine falloff)
    assert image[15, 15, 0] > image[4, 4, 0] > 0


def test_spotlight_cone_exponent_and_attenuation_follow_mujoco_light_fields():
    height_m, cutoff_deg, exponent = 0.5, 25.0, 2.0
    model, data = _model(f'<light name="spot" pos="0.1 0 {height_m}" dir="0 0 -1" cutoff="{cutoff_deg}" '
                         f'exponent="{exponent}" attenuation="1 0 2" diffuse="0.8 0.8 0.8" specular="0 0 0"/>'
                         '<geom type="plane" size="0 0 1" rgba="0.9 0.9 0.9 1"/>'
                         '<camera name="cam" pos="0 0 1" fovy="80"/>',
                         '<visual><headlight ambient="0.1 0.1 0.1" diffuse="0 0 0" specular="0 0 0"/></visual>')
    light = Light.from_model(model)
    assert light.is_point == (True,)
    image = _render(model, data, "cam", 32, 32, light=light).astype(float)
    rays = np.asarray(render.camera_rays(data.cam_xmat[0], model.cam_fovy[0], 32, 32))
    hits = render.cast_rays(RenderScene.from_model(model), data.geom_xpos, data.geom_xmat, data.cam_xpos[0], rays)
    points = data.cam_xpos[0] + np.asarray(hits.distance)[:, None] * rays
    to_light = np.array([0.1, 0.0, height_m]) - points
    dist = np.linalg.norm(to_light, axis=1)
    cos = to_light[:, 2] / dist  # = Lambert factor and cosine to the cone axis
    angle_deg = np.degrees(np.arccos(cos))
    expected = 0.9 * (0.1 + 0.8 * cos * np.where(angle_deg < cutoff_deg, cos ** exponent, 0.0) / (1 + 2 * dist ** 2))
    clear_of_rim = np.abs(angle_deg - cutoff_deg) > 1.0
    assert np.sum(angle_deg < cutoff_deg - 1) > 20 and np.sum(angle_deg > cutoff_deg + 1) > 20
    np.testing.assert_allclose(image[..., 0].reshape(-1)[clear_of_rim], 255 * expected[clear_of_rim], atol=1.0)


def test_geom_rgba_override_recolours_and_alpha_zero_hides_geom_and_its_shadow():
    model, data = _model('<geom type="plane" size="1 1 0.1" rgba="0.5 0.5 0.5 1"/>'
                         '<geom type="sphere" size="0.1" pos="0 0 0.3" rgba="1 0 0 1"/>'
                         '<camera name="cam" pos="0 0 1"/>')
    light = Light.directional((0.0, 0.0, -1.0), specular=(0.0, 0.0, 0.0), ambient=(0.2, 0.2, 0.2))
    recoloured = np.array([[0.5, 0.5, 0.5, 1.0], [0.0, 0.0, 1.0, 1.0]], np.float32)
    image = _render(model, data, "cam", 16, 16, light=light, shadows=True, geom_rgba=recoloured)
    assert image[8, 8, 2] > 150 and image[8, 8, 0] == 0
    hidden = recoloured.copy()
    hidden[1, 3] = 0.0
    floor_only = _render(model, data, "cam", 16, 16, light=light, shadows=True, geom_rgba=hidden)
    np.testing.assert_array_equal(floor_only, np.full((16, 16, 3), round(0.5 * 0.9 * 255)))  # lit, unshadowed
    # a geom transparent in the model stays in the scene, hidden until a world gives it an alpha
    model.geom_rgba[1, 3] = 0.0
    scene = RenderScene.from_model(model)
    assert scene.geom_ids == (0, 1)
    np.testing.assert_array_equal(_render(model, data, "cam", 16, 16, light=light, shadows=True, scene=scene),
                                  floor_only)
    np.testing.assert_array_equal(_render(model, data, "cam", 16, 16, light=light, shadows=True, scene=scene,
                                          geom_rgba=recoloured), image)


def test_vmap_over_worlds_equals_per_world_renders_and_compiles_once():
    model, data = _model('<geom type="plane" size="1 1 0.1" rgba="0.5 0.5 0.5 1"/>'
                         '<body name="ball" pos="0 0 0.1"><freejoint/><geom type="sphere" size="0.06" rgba="1 0 0 1"/>'
                         '</body><geom type="box" size="0.04 0.04 0.04" pos="0.15 0.1 0.04" rgba="0 1 0 1"/>'
                         '<camera name="cam" pos="0 -0.7 0.6" xyaxes="1 0 0 0 0.65 0.76" fovy="45"/>')
    scene = RenderScene.from_model(model)
    num_worlds = 3
    geom_xpos = np.repeat(data.geom_xpos[None], num_worlds, 0)
    geom_xpos[:, 1, :2] = np.array([[0.0, 0.0], [0.1, -0.05], [-0.12, 0.08]])  # the ball moves per world
    geom_xmat = np.repeat(data.geom_xmat[None], num_worlds, 0)
    rgba = np.repeat(model.geom_rgba[None], num_worlds, 0).astype(np.float32)
    rgba[2, 2] = [0.2, 0.3, 0.9, 1.0]
    lights = [Light.directional((0.2 * w, 0.1, -1.0), ambient=(0.2 + 0.1 * w,) * 3) for w in range(num_worlds)]
    batched_light = jax.tree.map(lambda *xs: jnp.stack(xs), *lights)
    traces = []

    def render_world(xpos, xmat, light, geom_rgba):
        traces.append(1)  # runs once per trace
        return render.render_camera(scene, xpos, xmat, data.cam_xpos[0], data.cam_xmat[0], fovy_deg=45.0,
                                    height=20, width=24, light=light, geom_rgba=geom_rgba, shadows=True)

    batched = jax.jit(jax.vmap(render_world))
    images = np.asarray(batched(geom_xpos, geom_xmat, batched_light, rgba))
    images_again = np.asarray(batched(geom_xpos + 0.01, geom_xmat, batched_light, rgba))
    assert len(traces) == 1 and images.shape == (num_worlds, 20, 24, 3) and images.dtype == np.uint8
    assert not np.array_equal(images, images_again)
    single = jax.jit(render_world)
    for w in range(num_worlds):
        np.testing.assert_array_equal(images[w], np.asarray(single(geom_xpos[w], geom_xmat[w], lights[w], rgba[w])))
    assert not np.array_equal(images[0], images[1])
    # tracing the image in passes (bounded memory, padded last pass) changes no pixel
    in_passes = jax.jit(lambda xpos: render.render_camera(
        scene, xpos, geom_xmat[0], data.cam_xpos[0], data.cam_xmat[0], fovy_deg=45.0, height=20, width=24,
        light=lights[0], geom_rgba=rgba[0], shadows=True, pixels_per_pass=7))
    np.testing.assert_array_equal(np.asarray(in_passes(geom_xpos[0])), images[0])


def test_render_cameras_reads_mjx_model_and_data():
    from mujoco import mjx

    model, data = _model('<geom type="plane" size="1 1 0.1" rgba="0.5 0.5 0.5 1"/>'
                         '<body pos="0 0 0.1" euler="0 90 0"><freejoint/>'
                         '<geom type="capsule" size="0.03 0.1" rgba="1 1 0 1"/></body>'
                         '<camera name="top" pos="0 0 1" fovy="50"/>'
                         '<camera name="side" pos="0 -1 0.2" xyaxes="1 0 0 0 0 1" fovy="30"/>')
    mjx_model = mjx.put_model(model, impl="jax")
    mjx_data = jax.jit(mjx.forward)(mjx_model, mjx.put_data(model, data, impl="jax"))
    scene = RenderScene.from_model(model)
    light = Light.from_model(model)
    render_both = jax.jit(lambda m, d, light: render.render_cameras(scene, m, d, ("side", 0), 16, 20, light))
    images = render_both(mjx_model, mjx_data, light)
    assert images.shape == (2, 16, 20, 3)
    np.testing.assert_array_equal(images[0], _render(model, data, "side", 16, 20, light=light, shadows=True,
                                                     scene=scene))
    np.testing.assert_array_equal(images[1], _render(model, data, "top", 16, 20, light=light, shadows=True,
                                                     scene=scene))


def test_light_from_model_and_per_world_overrides():
    model, _ = _model('<light name="sun" pos="0 0 2" dir="0 0.6 -0.8" directional="true" diffuse="0.5 0.4 0.3" '
                      'ambient="0.05 0.05 0.05"/><light name="bulb" pos="0.2 0 1" diffuse="0.2 0.2 0.2"/>'
                      '<geom type="sphere" size="0.1"/>',
                      '<visual><headlight ambient="0.1 0.1 0.1" diffuse="0.3 0.3 0.3" specular="0 0 0"/></visual>')
    light = Light.from_model(model)
    np.testing.assert_allclose(light.direction[0], [0, 0.6, -0.8], atol=1e-6)
    assert light.is_point == (False, True)
    np.testing.assert_allclose(light.ambient, [0.15, 0.15, 0.15], atol=1e-6)
    np.testing.assert_allclose(light.headlight_diffuse, [0.3, 0.3, 0.3])
    new_diffuse = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], np.float32)
    overridden = jax.jit(lambda d: Light.from_model(model, light_diffuse=d))(new_diffuse)
    np.testing.assert_array_equal(np.asarray(overridden.diffuse), new_diffuse)
    with pytest.raises(RenderError, match=r"light_diffuse has shape \(3,\); expected \(2, 3\)"):
        Light.from_model(model, light_diffuse=np.ones(3))


# ------------------------------------------------------------------------------------- same pixels everywhere


def test_golden_image_made_on_cpu():
    fixtures = np.load(FIXTURES)
    model = mujoco.MjModel.from_xml_string(str(fixtures["xml"]))
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    height, width = int(fixtures["height"]), int(fixtures["width"])
    image = _render(model, data, "oblique", height, width, light=Light.from_model(model), shadows=True)
    golden = fixtures["golden_rgb"]
    diff = np.abs(image.astype(int) - golden.astype(int))
    changed_pixels = np.mean(diff.max(-1) > 0)
    print(f"backend {jax.default_backend()}: max |diff| {diff.max()}, pixels changed {changed_pixels:.4%}, "
          f"channels off by > 1 level {np.mean(diff > 1):.4%}")
    # Identical on the machine that made it (jitted on CPU). Other XLA backends/CPUs may round the last float bit
    # differently (FMA contraction, fusion), which moves a pixel only where a value sits on a quantisation step,
    # a silhouette or checker edge (see render.py's docstring); eager op-by-op rendering on the same CPU already
    # changes 1 pixel of 3072 by one level.
    assert changed_pixels <= 0.005 and np.mean(diff > 1) <= 0.002
    if jax.default_backend() != "cpu":  # on an accelerator, also compare a full SO-101 frame with the host CPU
        from jaxact.sim import so101

        model = so101.load_model()
        data = mujoco.MjData(model)
        data.qpos[: so101.NUM_JOINTS] = so101.HOME_QPOS_RAD
        mujoco.mj_forward(model, data)
        scene, light = RenderScene.from_model(model, groups=so101.RENDER_GEOM_GROUPS), Light.from_model(model)
        images = {}
        for device in (jax.devices()[0], jax.devices("cpu")[0]):
            with jax.default_device(device):
                images[device.platform] = np.stack([_render(model, data, camera, 96, 128, light=light, shadows=True,
                                                            scene=scene).astype(int) for camera in ("top", "wrist")])
        frame_diff = np.abs(images[jax.default_backend()] - images["cpu"])
        print(f"SO-101 96x128 top+wrist, {jax.default_backend()} vs cpu: max |diff| {frame_diff.max()}, pixels "
              f"changed {np.mean(frame_diff.max(-1) > 0):.4%}, channels off by > 1 level {np.mean(frame_diff > 1):.4%}")
        assert np.mean(frame_diff.max(-1) > 0) <= 0.005 and np.mean(frame_diff > 1) <= 0.002


# ------------------------------------------------------------------------------------- faults


def test_bad_inputs_raise_clear_errors():
    model, data = _model('<geom type="sphere" size="0.1"/><camera name="cam" pos="0 0 1"/>')
    scene = RenderScene.from_model(model)
    with pytest.raises(RenderError, match=r"geom_rgba has shape \(2, 4\); expected \(1, 4\)"):
        render.render_camera(scene, data.geom_xpos, data.geom_xmat, data.cam_xpos[0], data.cam_xmat[0],
                             fovy_deg=45.0, height=8, width=8, geom_rgba=np.ones((2, 4)))
    with pytest.raises(RenderError, match="light must be a jaxact.sim.render.Light, got dict"):
        render.render_camera(scene, data.geom_xpos, data.geom_xmat, data.cam_xpos[0], data.cam_xmat[0],
                             fovy_deg=45.0, height=8, width=8, light={"dir": np.zeros(3)})
    with pytest.raises(RenderError, match=r"geom_xpos \(2, 3\)"):
        render.render_camera(scene, np.zeros((2, 3)), np.zeros((2, 9)), data.cam_xpos[0], data.cam_xmat[0],
                             fovy_deg=45.0, height=8, width=8)
    with pytest.raises(RenderError, match="image size must be positive"):
        render.render_camera(scene, data.geom_xpos, data.geom_xmat, data.cam_xpos[0], data.cam_xmat[0],
                             fovy_deg=45.0, height=0, width=8)
    with pytest.raises(RenderError, match=r"unknown camera 'wrist'; the model's cameras are \['cam'\]"):
        scene.camera_id("wrist")
    with pytest.raises(RenderError, match="direction must be a non-zero 3-vector"):
        Light.directional((0.0, 0.0, 0.0))
    mesh_model, _ = _model('<geom name="blob" type="mesh" mesh="tet"/><geom type="sphere" size="0.1"/>',
                           '<asset><mesh name="tet" vertex="0 0 0 1 0 0 0 1 0 0 0 1"/></asset>')
    with pytest.raises(RenderError, match=r"geom 'blob' \(id 0, group 0\) has type mjGEOM_MESH"):
        RenderScene.from_model(mesh_model)
    # ... and the same model is fine once the mesh is filtered out
    filtered = RenderScene.from_model(mesh_model, geom_filter=lambda m, g: m.geom_type[g] != mujoco.mjtGeom.mjGEOM_MESH)
    assert filtered.geom_ids == (1,)
    with pytest.raises(RenderError, match="no geom to draw"):
        RenderScene.from_model(mesh_model, groups=(4,))


# ------------------------------------------------------------------------------------- the SO-101 scene


@pytest.mark.parametrize("camera", ["top", "wrist"])
def test_so101_scene_pixels_hit_what_mj_ray_hits(camera):
    from jaxact.sim import so101

    model = so101.load_model()
    data = mujoco.MjData(model)
    data.qpos[: so101.NUM_JOINTS] = so101.HOME_QPOS_RAD
    mujoco.mj_forward(model, data)
    scene = RenderScene.from_model(model, groups=so101.RENDER_GEOM_GROUPS)
    height = width = 32
    cam = model.camera(camera).id
    rays = np.asarray(render.camera_rays(data.cam_xmat[cam], model.cam_fovy[cam], height, width))
    hits = jax.jit(render.cast_rays)(scene, data.geom_xpos, data.geom_xmat, data.cam_xpos[cam], rays)
    groups = np.array([g in so101.RENDER_GEOM_GROUPS for g in range(6)], np.uint8)
    reference = np.full(height * width, -1)
    for r in range(height * width):
        gid = np.zeros(1, np.int32)
        if mujoco.mj_ray(model, data, data.cam_xpos[cam], rays[r], groups, 1, -1, gid) >= 0:
            reference[r] = gid[0]
    assert np.mean(np.asarray(hits.geom_id) == reference) >= 0.99
    image = _render(model, data, camera, height, width, light=Light.from_model(model), shadows=True, scene=scene)
    assert image.shape == (32, 32, 3) and len(np.unique(image.reshape(-1, 3), axis=0)) > 10
    if camera == "top":  # the table fills the view around the arm, the cube shows
        assert np.mean(reference == model.geom("table").id) > 0.5
        assert model.geom("cube").id in np.asarray(hits.geom_id)
