"""Batched RGB rendering of MuJoCo primitive geoms by ray casting, in pure JAX (no OpenGL).

One primary ray per pixel centre is intersected analytically with every drawn geom (plane, sphere, capsule,
ellipsoid, cylinder, box); the nearest hit is shaded with ambient + Lambert diffuse + Blinn-Phong specular
light from directional or point lights, with optional hard shadows (one shadow ray per pixel per light).
Everything is elementwise float32 arithmetic (no matmuls, so no TF32 on GPU), so a camera render is one
fused (pixels x geoms) intersection per geom type followed by per-pixel shading; ``jax.vmap`` batches it
over worlds.

Conventions are MuJoCo's: a camera looks along -z of its frame with +y up (``cam_xmat`` columns are the
camera axes in world coordinates), ``fovy_deg`` is the vertical field of view (``mj_model.cam_fovy``),
pixels are square, and pixel (0, 0) is the top-left corner as in ``mujoco.Renderer`` output.

What "identical pixels on CPU and GPU" means here. Bit-identical images across XLA backends are NOT
guaranteed: the image is a deterministic function of its float32 inputs on one backend and machine (same
compiled program, same pixels, every run), and the colour is quantised with ``floor(255 * clip(c, 0, 1) +
0.5)``, but backends (and even jit vs. eager on one CPU) fuse and contract multiply-adds (FMA) differently
and round ``sqrt``/``pow``/division in the last bit. A pixel then changes only where a value sits within
~1e-6 of a quantisation step (one level of one channel), of a silhouette or texture edge, or of a depth tie
between two geoms. Measured: eager vs. jitted on the same CPU, 1 pixel of 3,072 differs, by one level.
``tests/sim/test_render.py::test_golden_image_made_on_cpu`` compares a committed jitted-CPU golden image and
bounds the difference (at most 0.5 % of pixels changed, at most 0.2 % of channels by more than one level);
it prints the measured numbers on whatever backend runs it.

Cost: per (ray, geom) the fused XLA code runs about 13 elementwise ops for a sphere, ~20-30 for a plane,
cylinder or ellipsoid and ~45 for a box or capsule (a box: 3 divisions; primary and shadow rays alike); per
pixel the shading adds a few hundred. Per-geom terms (camera and directional-light dependent) and per-ray
inputs are computed into their own buffers first (``_materialise``), so the (rays x geoms) fusions neither
recompute them nor materialise a (rays x geoms) array: XLA reduces over the geom axis inside the fusion.
Images are traced in passes of ``pixels_per_pass`` rays to bound memory under a large ``vmap``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

PLANE = int(mujoco.mjtGeom.mjGEOM_PLANE)
SPHERE = int(mujoco.mjtGeom.mjGEOM_SPHERE)
CAPSULE = int(mujoco.mjtGeom.mjGEOM_CAPSULE)
ELLIPSOID = int(mujoco.mjtGeom.mjGEOM_ELLIPSOID)
CYLINDER = int(mujoco.mjtGeom.mjGEOM_CYLINDER)
BOX = int(mujoco.mjtGeom.mjGEOM_BOX)
SUPPORTED_GEOM_TYPES = (PLANE, SPHERE, CAPSULE, ELLIPSOID, CYLINDER, BOX)
_TYPE_NAMES = {PLANE: "plane", SPHERE: "sphere", CAPSULE: "capsule", ELLIPSOID: "ellipsoid",
               CYLINDER: "cylinder", BOX: "box"}
# MuJoCo's default mjvOption.geomgroup shows geom groups 0, 1 and 2.
DEFAULT_VISIBLE_GROUPS = (0, 1, 2)

_TINY = 1e-12  # guards divisions by ray direction components
_SHADOW_BIAS_M = 1e-4  # shadow rays start this far off the surface, along its normal


class RenderError(ValueError):
    """A model or argument the renderer cannot draw; the message names the geom, camera or field."""


# ----------------------------------------------------------------------------------------------- lights



def _no_cone() -> dict[str, jax.Array]:
    """Light fields of one light without a spot cone or distance attenuation."""
    return dict(spot_cos_cutoff=jnp.full((1,), -2.0, jnp.float32), spot_exponent=jnp.zeros((1,), jnp.float32),
                attenuation=jnp.asarray([[1.0, 0.0, 0.0]], jnp.float32))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Light:
    """Lights of one world (add a leading axis to every field and ``vmap`` for per-world lighting).

    direction: (L, 3) direction the light travels for directional lights, the cone axis for spotlights
    (need not be unit length).
    position: (L, 3) world position, for point lights.
    is_point: L bools (static, a tuple): True for a point light (uses ``position``), False for directional
    (uses ``direction``; its shadow rays share one direction, which halves their cost).
    spot_cos_cutoff: (L,) a point light lights only where the angle from ``direction`` has a cosine at least
    this (-2: no cone); spot_exponent: (L,) the intensity there scales with that cosine to this power.
    attenuation: (L, 3) a point light's intensity scales by 1 / (a0 + a1 d + a2 d^2) at distance d.
    diffuse: (L, 3) diffuse RGB intensity; specular: (L, 3) specular RGB intensity.
    cast_shadow: (L,) bool, whether the light casts shadows (when rendering with ``shadows=True``).
    ambient: (3,) ambient RGB intensity, applied once.
    headlight_diffuse, headlight_specular: (3,) a directional light travelling along each camera's optical
    axis, as MuJoCo's headlight (never shadowed: it shines from the eye).
    """

    direction: jax.Array
    position: jax.Array
    is_point: tuple[bool, ...] = dataclasses.field(metadata=dict(static=True))
    diffuse: jax.Array
    specular: jax.Array
    cast_shadow: jax.Array
    ambient: jax.Array
    headlight_diffuse: jax.Array
    headlight_specular: jax.Array
    spot_cos_cutoff: jax.Array
    spot_exponent: jax.Array
    attenuation: jax.Array

    @property
    def num_lights(self) -> int:
        return len(self.is_point)

    @staticmethod
    def directional(direction: Sequence[float] = (0.3, 0.2, -1.0), *, diffuse: Sequence[float] = (0.7, 0.7, 0.7),
                    specular: Sequence[float] = (0.3, 0.3, 0.3), ambient: Sequence[float] = (0.3, 0.3, 0.3),
                    cast_shadow: bool = True, headlight_diffuse: Sequence[float] = (0.0, 0.0, 0.0),
                    headlight_specular: Sequence[float] = (0.0, 0.0, 0.0)) -> Light:
        """One directional light travelling along ``direction`` (world frame), plus an optional headlight."""
        direction = np.asarray(direction, np.float32).reshape(3)
        if not np.linalg.norm(direction) > 0:
            raise RenderError(f"Light.directional: direction must be a non-zero 3-vector, got {direction.tolist()}")
        return Light(direction=jnp.asarray(direction[None]), position=jnp.zeros((1, 3), jnp.float32),
                     is_point=(False,), diffuse=jnp.asarray([diffuse], jnp.float32),
                     specular=jnp.asarray([specular], jnp.float32), cast_shadow=jnp.asarray([cast_shadow]),
                     ambient=jnp.asarray(ambient, jnp.float32),
                     headlight_diffuse=jnp.asarray(headlight_diffuse, jnp.float32),
                     headlight_specular=jnp.asarray(headlight_specular, jnp.float32), **_no_cone())

    @staticmethod
    def point(position: Sequence[float], *, diffuse: Sequence[float] = (0.7, 0.7, 0.7),
              specular: Sequence[float] = (0.3, 0.3, 0.3), ambient: Sequence[float] = (0.3, 0.3, 0.3),
              cast_shadow: bool = True, headlight_diffuse: Sequence[float] = (0.0, 0.0, 0.0),
              headlight_specular: Sequence[float] = (0.0, 0.0, 0.0)) -> Light:
        """One point light at ``position`` (world frame), no distance attenuation, plus an optional headlight."""
        return Light(direction=jnp.asarray([[0.0, 0.0, -1.0]], jnp.float32),
                     position=jnp.asarray([position], jnp.float32), is_point=(True,),
                     diffuse=jnp.asarray([diffuse], jnp.float32), specular=jnp.asarray([specular], jnp.float32),
                     cast_shadow=jnp.asarray([cast_shadow]), ambient=jnp.asarray(ambient, jnp.float32),
                     headlight_diffuse=jnp.asarray(headlight_diffuse, jnp.float32),
                     headlight_specular=jnp.asarray(headlight_specular, jnp.float32), **_no_cone())

    @staticmethod
    def from_model(mj_model: mujoco.MjModel, *, light_dir=None, light_pos=None, light_diffuse=None,
                   light_specular=None, light_ambient=None) -> Light:
        """The model's active lights, in world coordinates at the model's default pose.

        Directional lights stay directional; spot and point lights are point lights, spots with MuJoCo's
        cone (``cutoff`` in degrees, ``exponent``) and both with its ``attenuation``. Ambient is the
        headlight's ambient plus every active light's; the headlight
        (``visual/headlight``, when active) shines along each camera's optical axis. A model without
        active lights gets only its headlight, as in MuJoCo.

        The keyword arrays (nlight, 3), e.g. a world's randomised ``mjx.Model`` fields, replace the model's
        values (they may be traced: this is jit/vmap-able); ``light_dir``/``light_pos`` overrides are only
        allowed for lights on the world body (their model frame is the world frame).
        """
        head = mj_model.vis.headlight
        head_on = float(bool(head.active))
        head_diffuse = np.asarray(head.diffuse, np.float32) * head_on
        head_specular = np.asarray(head.specular, np.float32) * head_on
        active = np.asarray([i for i in range(mj_model.nlight) if mj_model.light_active[i]], np.int64)
        if active.size == 0:  # as in MuJoCo: only the headlight
            none3 = jnp.zeros((0, 3), jnp.float32)
            return Light(direction=none3, position=none3, is_point=(), diffuse=none3, specular=none3,
                         cast_shadow=jnp.zeros((0,), bool), ambient=jnp.asarray(head.ambient * head_on, jnp.float32),
                         headlight_diffuse=jnp.asarray(head_diffuse), headlight_specular=jnp.asarray(head_specular),
                         spot_cos_cutoff=jnp.zeros((0,), jnp.float32), spot_exponent=jnp.zeros((0,), jnp.float32),
                         attenuation=none3)
        data = mujoco.MjData(mj_model)
        mujoco.mj_forward(mj_model, data)

        def field(name, override, default):
            if override is None:
                return jnp.asarray(default[active], jnp.float32)
            override = jnp.asarray(override, jnp.float32)
            if override.shape != (mj_model.nlight, 3):
                raise RenderError(f"Light.from_model: {name} has shape {override.shape}; expected "
                                  f"({mj_model.nlight}, 3), one row per model light")
            return override[active]

        for name, override in (("light_dir", light_dir), ("light_pos", light_pos)):
            moving = [int(i) for i in active if int(mj_model.light_bodyid[i]) != 0]
            if override is not None and moving:
                raise RenderError(f"Light.from_model: {name} override given but lights {moving} sit on moving "
                                  f"bodies; only world-body lights can take model-frame overrides")
        ambient = field("light_ambient", light_ambient, mj_model.light_ambient).sum(0) + head.ambient * head_on
        directional = int(mujoco.mjtLightType.mjLIGHT_DIRECTIONAL)
        spot = mj_model.light_type[active] == int(mujoco.mjtLightType.mjLIGHT_SPOT)
        cos_cutoff = np.where(spot, np.cos(np.deg2rad(mj_model.light_cutoff[active])), -2.0).astype(np.float32)
        attenuation = np.where((mj_model.light_type[active] == directional)[:, None], np.float32([1, 0, 0]),
                               mj_model.light_attenuation[active]).astype(np.float32)
        return Light(direction=field("light_dir", light_dir, data.light_xdir),
                     position=field("light_pos", light_pos, data.light_xpos),
                     is_point=tuple(bool(t != directional) for t in mj_model.light_type[active]),
                     diffuse=field("light_diffuse", light_diffuse, mj_model.light_diffuse),
                     specular=field("light_specular", light_specular, mj_model.light_specular),
                     cast_shadow=jnp.asarray(mj_model.light_castshadow[active].astype(bool)),
                     ambient=ambient.astype(jnp.float32), headlight_diffuse=jnp.asarray(head_diffuse),
                     headlight_specular=jnp.asarray(head_specular), spot_cos_cutoff=jnp.asarray(cos_cutoff),
                     spot_exponent=jnp.asarray(np.where(spot, mj_model.light_exponent[active], 0.0), jnp.float32),
                     attenuation=jnp.asarray(attenuation))


# ----------------------------------------------------------------------------------------------- scene


def _default_rgba(mj_model: mujoco.MjModel, geom_id: int) -> np.ndarray:
    """MuJoCo's rule: a geom with a material and the default rgba (0.5 0.5 0.5 1) takes the material's."""
    rgba = np.asarray(mj_model.geom_rgba[geom_id], np.float32)
    matid = int(mj_model.geom_matid[geom_id])
    if matid >= 0 and np.array_equal(rgba, np.float32([0.5, 0.5, 0.5, 1.0])):
        rgba = np.asarray(mj_model.mat_rgba[matid], np.float32)
    return rgba


def _rgb_texture_id(mj_model: mujoco.MjModel, matid: int) -> int:
    if matid < 0:
        return -1
    texid = np.asarray(mj_model.mat_texid[matid]).reshape(-1)
    role = int(mujoco.mjtTextureRole.mjTEXROLE_RGB)
    tex = int(texid[role]) if texid.size > role else int(texid[0])
    if tex < 0 or int(mj_model.tex_type[tex]) != int(mujoco.mjtTexture.mjTEXTURE_2D):
        return -1  # cube and skybox textures are not drawn
    return tex


@jax.tree_util.register_pytree_node_class
class RenderScene:
    """The drawn geoms of a model, grouped by type (static structure) with their per-geom constants.

    Array fields (D = number of drawn geoms, in ``geom_ids`` order):
      size (D, 3) MuJoCo geom_size; rgba (D, 4) base colour; specular (D,), shininess (D,) (MuJoCo's 0-1),
      emission (D,); tex_adr/tex_width/tex_height (D,) int32 into ``texture`` (flat (N, 3) float32 RGB in
      [0, 1]; tex_adr -1: untextured), tex_repeat (D, 2), tex_uniform (D,) bool; background (3,).
    Static fields: geom_ids (model geom ids drawn), groups ((geom type, start, stop), ...), ngeom (model
    geom count), camera_names, znear_m (primary rays start this far from the camera), textured.
    """

    def __init__(self, *, size, rgba, specular, shininess, emission, tex_adr, tex_width, tex_height, tex_repeat,
                 tex_uniform, texture, background, geom_ids, groups, ngeom, camera_names, znear_m, textured):
        self.size, self.rgba, self.specular, self.shininess, self.emission = size, rgba, specular, shininess, emission
        self.tex_adr, self.tex_width, self.tex_height = tex_adr, tex_width, tex_height
        self.tex_repeat, self.tex_uniform, self.texture, self.background = tex_repeat, tex_uniform, texture, background
        self.geom_ids: tuple[int, ...] = tuple(geom_ids)
        self.groups: tuple[tuple[int, int, int], ...] = tuple(groups)
        self.ngeom, self.camera_names, self.znear_m, self.textured = ngeom, tuple(camera_names), znear_m, textured

    _ARRAY_FIELDS = ("size", "rgba", "specular", "shininess", "emission", "tex_adr", "tex_width", "tex_height",
                     "tex_repeat", "tex_uniform", "texture", "background")

    def tree_flatten(self):
        aux = (self.geom_ids, self.groups, self.ngeom, self.camera_names, self.znear_m, self.textured)
        return tuple(getattr(self, f) for f in self._ARRAY_FIELDS), aux

    @classmethod
    def tree_unflatten(cls, aux, children):
        geom_ids, groups, ngeom, camera_names, znear_m, textured = aux
        return cls(**dict(zip(cls._ARRAY_FIELDS, children)), geom_ids=geom_ids, groups=groups, ngeom=ngeom,
                   camera_names=camera_names, znear_m=znear_m, textured=textured)

    @property
    def num_drawn(self) -> int:
        return len(self.geom_ids)

    def camera_id(self, camera: int | str) -> int:
        """A model camera id from a name or an id."""
        if isinstance(camera, str):
            if camera not in self.camera_names:
                raise RenderError(f"unknown camera {camera!r}; the model's cameras are {list(self.camera_names)}")
            return self.camera_names.index(camera)
        camera = int(camera)
        if not 0 <= camera < len(self.camera_names):
            raise RenderError(f"camera id {camera} out of range: the model has {len(self.camera_names)} cameras")
        return camera

    @classmethod
    def from_model(cls, mj_model: mujoco.MjModel, *, groups: Sequence[int] = DEFAULT_VISIBLE_GROUPS,
                   geom_filter: Callable[[mujoco.MjModel, int], bool] | None = None,
                   background: Sequence[float] = (0.0, 0.0, 0.0), znear_m: float | None = None) -> RenderScene:
        """Collect the geoms to draw.

        A geom is drawn when its group is in ``groups`` (MuJoCo's default visible groups 0-2) and
        ``geom_filter(mj_model, geom_id)`` (if given) is True; one whose alpha is 0 (in the model, or per world
        in a ``geom_rgba`` override) is kept in the scene but hidden, so a world can show it by colour
        alone. Drawn geoms must be primitives
        (plane, sphere, capsule, ellipsoid, cylinder, box); a drawn mesh/hfield/sdf raises ``RenderError``
        naming it (exclude it with ``groups`` or ``geom_filter``). Colours follow MuJoCo (geom rgba, or the
        material's when the geom keeps the default rgba); a plane's 2D RGB texture is sampled (nearest texel)
        and multiplied in; other textures are ignored; alpha only decides visibility (no transparency).
        ``znear_m`` defaults to MuJoCo's near clip, ``vis.map.znear * stat.extent``.
        """
        groups = tuple(int(g) for g in groups)
        drawn = []
        for geom_id in range(mj_model.ngeom):
            if int(mj_model.geom_group[geom_id]) not in groups:
                continue
            if geom_filter is not None and not geom_filter(mj_model, geom_id):
                continue
            gtype = int(mj_model.geom_type[geom_id])
            if gtype not in SUPPORTED_GEOM_TYPES:
                name = mujoco.mj_id2name(mj_model, mujoco.mjtObj.mjOBJ_GEOM, geom_id) or f"#{geom_id}"
                raise RenderError(
                    f"geom {name!r} (id {geom_id}, group {int(mj_model.geom_group[geom_id])}) has type "
                    f"{mujoco.mjtGeom(gtype).name}; the renderer draws only "
                    f"{[_TYPE_NAMES[t] for t in SUPPORTED_GEOM_TYPES]}: exclude it with groups= or geom_filter=")
            drawn.append((gtype, geom_id))
        if not drawn:
            raise RenderError(f"no geom to draw: none is a visible primitive in groups {groups} passing geom_filter")
        drawn.sort()  # by type, then id: each type's geoms are one contiguous slice
        geom_ids = [g for _, g in drawn]
        type_groups, start = [], 0
        for gtype in sorted({t for t, _ in drawn}):
            count = sum(1 for t, _ in drawn if t == gtype)
            type_groups.append((gtype, start, start + count))
            start += count

        tex_chunks, tex_offsets, n_texels = [], {}, 0
        tex_adr, tex_w, tex_h, tex_rep, tex_uni = [], [], [], [], []
        for gtype, geom_id in drawn:
            matid = int(mj_model.geom_matid[geom_id])
            tex = _rgb_texture_id(mj_model, matid) if gtype == PLANE else -1
            if tex >= 0 and tex not in tex_offsets:
                w, h, nch = int(mj_model.tex_width[tex]), int(mj_model.tex_height[tex]), int(mj_model.tex_nchannel[tex])
                adr = int(mj_model.tex_adr[tex])
                texels = np.asarray(mj_model.tex_data[adr:adr + w * h * nch], np.float32).reshape(h * w, nch)
                texels = np.repeat(texels[:, :1], 3, axis=1) if nch == 1 else texels[:, :3]
                tex_offsets[tex] = n_texels
                tex_chunks.append(texels / 255.0)
                n_texels += h * w
            tex_adr.append(tex_offsets[tex] if tex >= 0 else -1)
            tex_w.append(int(mj_model.tex_width[tex]) if tex >= 0 else 1)
            tex_h.append(int(mj_model.tex_height[tex]) if tex >= 0 else 1)
            tex_rep.append(np.asarray(mj_model.mat_texrepeat[matid] if tex >= 0 else (1.0, 1.0), np.float32))
            tex_uni.append(bool(mj_model.mat_texuniform[matid]) if tex >= 0 else False)
        texture = np.concatenate(tex_chunks) if tex_chunks else np.ones((1, 3), np.float32)

        def material(field, default):
            return np.asarray([float(getattr(mj_model, field)[m]) if m >= 0 else default
                               for m in (int(mj_model.geom_matid[g]) for g in geom_ids)], np.float32)

        cameras = tuple(mujoco.mj_id2name(mj_model, mujoco.mjtObj.mjOBJ_CAMERA, i) or f"camera{i}"
                        for i in range(mj_model.ncam))
        if znear_m is None:
            znear_m = float(mj_model.vis.map.znear * mj_model.stat.extent)
        return cls(size=jnp.asarray(mj_model.geom_size[geom_ids], jnp.float32),
                   rgba=jnp.asarray(np.stack([_default_rgba(mj_model, g) for g in geom_ids])),
                   specular=jnp.asarray(material("mat_specular", 0.5)),
                   shininess=jnp.asarray(material("mat_shininess", 0.5)),
                   emission=jnp.asarray(material("mat_emission", 0.0)),
                   tex_adr=jnp.asarray(tex_adr, jnp.int32), tex_width=jnp.asarray(tex_w, jnp.int32),
                   tex_height=jnp.asarray(tex_h, jnp.int32), tex_repeat=jnp.asarray(np.stack(tex_rep)),
                   tex_uniform=jnp.asarray(tex_uni), texture=jnp.asarray(texture, jnp.float32),
                   background=jnp.asarray(background, jnp.float32), geom_ids=geom_ids, groups=type_groups,
                   ngeom=int(mj_model.ngeom), camera_names=cameras, znear_m=float(znear_m), textured=bool(tex_chunks))


# ----------------------------------------------------------------------------------------------- rays


def _dot(a, b):
    """Dot product of two 3-tuples of broadcastable arrays, as explicit multiply-adds."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _rowdot(a, b):
    """Row-wise dot product of (R, 3) arrays as explicit multiply-adds, (R, 1) (no backend reduction kernels)."""
    return a[:, 0:1] * b[:, 0:1] + a[:, 1:2] * b[:, 1:2] + a[:, 2:3] * b[:, 2:3]


def _safe(x):
    """x with magnitudes below _TINY replaced by _TINY (keeps 1/x finite; the slab tests below give the same
    answer for either sign of a ray component that small)."""
    return jnp.where(jnp.abs(x) < _TINY, _TINY, x)


def _materialise(x):
    """x, computed into its own buffer: a reduction is a fusion root that XLA does not duplicate into its
    consumers (``optimization_barrier`` is removed before fusion and does not stop that); adding 0 is exact."""
    return jnp.sum(jnp.stack([x, jnp.zeros_like(x)], axis=-1), axis=-1)


def _hoist(x):
    """A per-geom (1, n) term computed once per geom, not once per (ray, geom) inside the fusion."""
    return _materialise(x) if x.shape[0] == 1 else x


def _group_distances(gtype, pos, mat, size, origin, direction, tmin):
    """Entry distance of rays into one type's geoms; inf where missed.

    pos (n, 3), mat (n, 3, 3), size (n, 3); origin and direction (R, 3) or (1, 3) (a (1, 3) one is shared by
    every ray: its per-geom terms are computed once), directions unit length. Returns (R, n). Only
    front-facing entries beyond ``tmin`` count (a ray starting inside a geom misses it).
    """
    inf = jnp.float32(jnp.inf)
    h = _hoist
    oc = tuple(h(origin[:, None, k] - pos[None, :, k]) for k in range(3))  # ray origin relative to geom centre
    d = tuple(direction[:, None, k] for k in range(3))
    axis = lambda k: tuple(mat[None, :, j, k] for j in range(3))  # local axis k in world coordinates  # noqa: E731
    s0, s1, s2 = (size[None, :, k] for k in range(3))

    if gtype == SPHERE:
        b = _dot(d, oc)
        disc = b * b - h(_dot(oc, oc) - s0 * s0)
        t = -b - jnp.sqrt(jnp.maximum(disc, 0.0))
        return jnp.where((disc >= 0) & (t > tmin), t, inf)

    if gtype in (CAPSULE, CYLINDER):
        z = axis(2)
        dz, oz = h(_dot(d, z)), h(_dot(oc, z))
        b_full, c_full = _dot(d, oc), h(_dot(oc, oc))
        a_xy = h(jnp.maximum(1.0 - dz * dz, 0.0))
        parallel = a_xy < 1e-9
        inv_a = h(1.0 / jnp.where(parallel, 1.0, a_xy))
        b_xy = b_full - dz * oz
        c_xy = h(c_full - oz * oz - s0 * s0)
        disc = b_xy * b_xy - a_xy * c_xy
        sq = jnp.sqrt(jnp.maximum(disc, 0.0))
        if gtype == CAPSULE:
            t_side = (-b_xy - sq) * inv_a
            t = jnp.where((disc >= 0) & ~parallel & (jnp.abs(oz + t_side * dz) <= s1) & (t_side > tmin), t_side, inf)
            for sign in (1.0, -1.0):  # the end spheres at local z = +-half-length
                b_cap = b_full - sign * s1 * dz
                disc_cap = b_cap * b_cap - h(c_full - 2.0 * sign * s1 * oz + s1 * s1 - s0 * s0)
                t_cap = -b_cap - jnp.sqrt(jnp.maximum(disc_cap, 0.0))
                t = jnp.minimum(t, jnp.where((disc_cap >= 0) & (t_cap > tmin), t_cap, inf))
            return t
        t_in = jnp.where(parallel, -inf, (-b_xy - sq) * inv_a)
        t_out = jnp.where(parallel, inf, (-b_xy + sq) * inv_a)
        radial_ok = jnp.where(parallel, c_xy <= 0, disc >= 0)
        inv_dz = h(1.0 / _safe(dz))
        tz1, tz2 = h(-s1 - oz) * inv_dz, h(s1 - oz) * inv_dz
        near = jnp.maximum(t_in, jnp.minimum(tz1, tz2))
        far = jnp.minimum(t_out, jnp.maximum(tz1, tz2))
        return jnp.where(radial_ok & (near <= far) & (near > tmin), near, inf)

    if gtype == PLANE:
        z = axis(2)
        dn = h(_dot(d, z))
        t = -h(_dot(oc, z)) * h(1.0 / _safe(dn))
        ok = (dn < -_TINY) & (t > tmin)
        for k, half in ((0, s0), (1, s1)):
            a = axis(k)
            coord = h(_dot(oc, a)) + t * h(_dot(d, a))
            ok &= (half <= 0) | (jnp.abs(coord) <= half)
        return jnp.where(ok, t, inf)

    # box and ellipsoid need the full local frame
    lo = tuple(h(_dot(oc, axis(k))) for k in range(3))
    ld = tuple(h(_dot(d, axis(k))) for k in range(3))
    if gtype == ELLIPSOID:
        inv_s = (h(1.0 / s0), h(1.0 / s1), h(1.0 / s2))
        lo = tuple(h(lo[k] * inv_s[k]) for k in range(3))
        ld = tuple(h(ld[k] * inv_s[k]) for k in range(3))
        a, b, c = h(_dot(ld, ld)), _dot(ld, lo), h(_dot(lo, lo) - 1.0)
        disc = b * b - a * c
        t = (-b - jnp.sqrt(jnp.maximum(disc, 0.0))) * h(1.0 / a)
        return jnp.where((disc >= 0) & (t > tmin), t, inf)
    if gtype == BOX:
        near, far = None, None
        for k, half in enumerate((s0, s1, s2)):
            inv = h(1.0 / _safe(ld[k]))
            t1, t2 = h(-half - lo[k]) * inv, h(half - lo[k]) * inv
            lo_t, hi_t = jnp.minimum(t1, t2), jnp.maximum(t1, t2)
            near = lo_t if near is None else jnp.maximum(near, lo_t)
            far = hi_t if far is None else jnp.minimum(far, hi_t)
        return jnp.where((near <= far) & (near > tmin), near, inf)
    raise RenderError(f"unsupported geom type {gtype}")


def _nearest(scene: RenderScene, pos, mat, origin, direction, tmin, *, visible=None, with_index=True,
             skip_planes=False):
    """Nearest entry over the drawn geoms: (distance (R,), drawn index (R,) int32 or None); inf where missed.

    visible: optional (D,) bool, False hides a drawn geom (e.g. alpha 0 in a per-world colour override).
    """
    # materialise the rays first: XLA would otherwise recompute their producers (for shadow rays: the whole
    # primary hit and normal) inside every (rays x geoms) fusion
    origin, direction = _materialise(origin), _materialise(direction)
    best_t, best_i = None, None
    for gtype, start, stop in scene.groups:
        if skip_planes and gtype == PLANE:
            continue
        t = _group_distances(gtype, pos[start:stop], mat[start:stop], scene.size[start:stop], origin, direction, tmin)
        if visible is not None:
            t = jnp.where(visible[None, start:stop], t, jnp.inf)
        group_t = jnp.min(t, axis=1)
        group_i = (jnp.argmin(t, axis=1).astype(jnp.int32) + start) if with_index else None
        if best_t is None:
            best_t, best_i = group_t, group_i
        else:
            closer = group_t < best_t
            best_t = jnp.where(closer, group_t, best_t)
            best_i = jnp.where(closer, group_i, best_i) if with_index else None
    if best_t is None:  # every group skipped
        best_t = jnp.full((max(origin.shape[0], direction.shape[0]),), jnp.inf, jnp.float32)
    # materialised: single-geom groups are plain elementwise code that every consumer would otherwise redo
    return _materialise(best_t), (None if best_i is None else _materialise(best_i))


def _drawn_poses(scene: RenderScene, geom_xpos, geom_xmat):
    ids = np.asarray(scene.geom_ids)
    geom_xpos = jnp.asarray(geom_xpos, jnp.float32)
    geom_xmat = jnp.asarray(geom_xmat, jnp.float32).reshape(-1, 3, 3)
    if geom_xpos.shape != (scene.ngeom, 3) or geom_xmat.shape[0] != scene.ngeom:
        raise RenderError(f"geom_xpos {geom_xpos.shape} / geom_xmat {geom_xmat.shape}: expected ({scene.ngeom}, 3) "
                          f"and ({scene.ngeom}, 3, 3) for the model's {scene.ngeom} geoms")
    return geom_xpos[ids], geom_xmat[ids]


class RayHits(NamedTuple):
    """Nearest hits of R rays: distance (R,) float32 along the unit direction (inf where missed), geom_id (R,)
    int32 model geom id (-1 where missed), normal (R, 3) outward unit surface normal (zeros where missed)."""

    distance: jax.Array
    geom_id: jax.Array
    normal: jax.Array


def cast_rays(scene: RenderScene, geom_xpos, geom_xmat, origins, directions, *, tmin: float = 0.0) -> RayHits:
    """Nearest hit of rays against the drawn geoms (the renderer's own intersection code; cf. ``mujoco.mj_ray``).

    origins (R, 3) or (3,), directions (R, 3) (any non-zero length); geom_xpos (ngeom, 3), geom_xmat
    (ngeom, 3, 3) or (ngeom, 9). Only front-facing entries count: a ray starting inside a geom misses it.
    """
    pos, mat = _drawn_poses(scene, geom_xpos, geom_xmat)
    directions = jnp.asarray(directions, jnp.float32).reshape(-1, 3)
    directions = directions / jnp.sqrt(_rowdot(directions, directions))
    origins = jnp.broadcast_to(jnp.asarray(origins, jnp.float32).reshape(-1, 3), directions.shape)
    t, idx = _nearest(scene, pos, mat, origins, directions, tmin)
    hit = jnp.isfinite(t)
    idx = jnp.where(hit, idx, 0)
    normal, _, _ = _surface(scene, pos, mat, idx, origins + jnp.where(hit, t, 0.0)[:, None] * directions)
    geom_id = jnp.where(hit, jnp.asarray(scene.geom_ids, jnp.int32)[idx], -1)
    return RayHits(distance=t, geom_id=geom_id, normal=jnp.where(hit[:, None], normal, 0.0))


def camera_rays(cam_xmat, fovy_deg, height: int, width: int):
    """Unit world-frame ray directions through pixel centres, (height * width, 3), row-major from top-left."""
    cam_xmat = jnp.asarray(cam_xmat, jnp.float32).reshape(3, 3)
    tan_half = jnp.tan(jnp.deg2rad(jnp.asarray(fovy_deg, jnp.float32)) / 2.0)
    rows = (np.arange(height, dtype=np.float32) + 0.5) / height
    cols = (np.arange(width, dtype=np.float32) + 0.5) / width
    y = ((1.0 - 2.0 * rows)[:, None] * np.ones((1, width), np.float32)).reshape(-1)  # +1 at the top
    x = ((2.0 * cols - 1.0)[None, :] * np.ones((height, 1), np.float32) * (width / height)).reshape(-1)
    cx, cy = x * tan_half, y * tan_half
    world = [cx * cam_xmat[k, 0] + cy * cam_xmat[k, 1] - cam_xmat[k, 2] for k in range(3)]
    norm = jnp.sqrt(world[0] * world[0] + world[1] * world[1] + world[2] * world[2])
    return jnp.stack([w / norm for w in world], axis=1)


# ----------------------------------------------------------------------------------------------- shading


def _surface(scene: RenderScene, pos, mat, idx, points):
    """Outward world normals (R, 3) and local hit points (3-tuple of (R,)) at ``points`` on drawn geoms ``idx``."""
    p_pos, p_mat, size = pos[idx], mat[idx], scene.size[idx]
    rel = tuple(points[:, k] - p_pos[:, k] for k in range(3))
    local = _materialise(jnp.stack([_dot(rel, tuple(p_mat[:, j, k] for j in range(3))) for k in range(3)], axis=1))
    local = (local[:, 0], local[:, 1], local[:, 2])
    gtype = jnp.zeros(idx.shape, jnp.int32)
    for t, start, stop in scene.groups:
        gtype = jnp.where((idx >= start) & (idx < stop), t, gtype)
    x, y, z = local
    sx, sy, sz = size[:, 0], size[:, 1], size[:, 2]
    one, zero = jnp.ones_like(x), jnp.zeros_like(x)
    # box: the face whose slab the point is deepest on
    ax, ay, az = jnp.abs(x) / sx, jnp.abs(y) / jnp.maximum(sy, _TINY), jnp.abs(z) / jnp.maximum(sz, _TINY)
    on_x = (ax >= ay) & (ax >= az)
    on_y = ~on_x & (ay >= az)
    on_z = ~on_x & ~on_y
    box = (jnp.where(on_x, jnp.sign(x), 0.0), jnp.where(on_y, jnp.sign(y), 0.0), jnp.where(on_z, jnp.sign(z), 0.0))
    capsule = (x, y, z - jnp.clip(z, -sy, sy))
    radial = jnp.sqrt(x * x + y * y)
    on_cap = jnp.abs(z) / jnp.maximum(sy, _TINY) >= radial / sx
    cylinder = (jnp.where(on_cap, 0.0, x), jnp.where(on_cap, 0.0, y), jnp.where(on_cap, jnp.sign(z), 0.0))
    ellipsoid = (x / (sx * sx), y / jnp.maximum(sy * sy, _TINY), z / jnp.maximum(sz * sz, _TINY))
    candidates = {SPHERE: (x, y, z), CAPSULE: capsule, ELLIPSOID: ellipsoid, CYLINDER: cylinder, BOX: box,
                  PLANE: (zero, zero, one)}
    normal_local = [zero, zero, zero]
    for t, _, _ in scene.groups:
        for k in range(3):
            normal_local[k] = jnp.where(gtype == t, candidates[t][k], normal_local[k])
    normal_local = _materialise(jnp.stack(normal_local, axis=1))
    normal_local = (normal_local[:, 0], normal_local[:, 1], normal_local[:, 2])
    normal = [_dot(normal_local, tuple(p_mat[:, k, j] for j in range(3))) for k in range(3)]
    length = jnp.sqrt(_dot(normal, normal))
    normal = jnp.stack([n / jnp.maximum(length, _TINY) for n in normal], axis=1)
    return normal, local, gtype


def _texture_rgb(scene: RenderScene, idx, local, gtype):
    """Texture colour (R, 3) of plane hits (ones elsewhere), nearest texel, repeating."""
    adr, w, h = scene.tex_adr[idx], scene.tex_width[idx], scene.tex_height[idx]
    rep, uniform, size = scene.tex_repeat[idx], scene.tex_uniform[idx], scene.size[idx]
    # MuJoCo's plane mapping (checked against mujoco.Renderer): texture columns run along +x from the
    # plane's -x edge, rows along -y from its +y edge; one texture spans 2 / texrepeat metres (texuniform)
    # or the plane's full extent / texrepeat; an infinite plane's edges are taken at 0.
    coords = []
    for k, sign in ((0, 1.0), (1, -1.0)):
        half = jnp.maximum(size[:, k], 0.0)
        per_unit = jnp.where(uniform | (half <= 0), rep[:, k] / 2.0, rep[:, k] / jnp.maximum(2.0 * half, _TINY))
        u = (half + sign * local[k]) * per_unit
        coords.append(u - jnp.floor(u))
    col = jnp.clip(jnp.floor(coords[0] * w.astype(jnp.float32)).astype(jnp.int32), 0, w - 1)
    row = jnp.clip(jnp.floor(coords[1] * h.astype(jnp.float32)).astype(jnp.int32), 0, h - 1)
    texel = scene.texture[jnp.clip(adr + row * w + col, 0, scene.texture.shape[0] - 1)]
    use = ((adr >= 0) & (gtype == PLANE))[:, None]
    return jnp.where(use, texel, 1.0)


def _shade(scene: RenderScene, pos, mat, light: Light, rgba_drawn, origin, direction, t, idx, *, shadows: bool,
           visible=None, camera_back):
    """Linear RGB (R, 3) in [0, 1] of each ray's nearest hit; background where missed.

    camera_back: (1, 3) the camera's +z axis (towards the viewer), the direction to the headlight.
    """
    hit = jnp.isfinite(t)
    t_safe = jnp.where(hit, t, 0.0)
    idx = jnp.where(hit, idx, 0)
    points = origin + t_safe[:, None] * direction
    normal, local, gtype = _surface(scene, pos, mat, idx, points)
    facing = _rowdot(normal, direction) > 0
    # per-pixel values many later expressions read: computed once, not re-derived inside each consumer fusion
    normal = _materialise(jnp.where(facing, -normal, normal))
    base = rgba_drawn[idx, :3]
    if scene.textured:
        base = base * _texture_rgb(scene, idx, local, gtype)
    base, points = _materialise(base), _materialise(points)
    spec_strength, exponent = scene.specular[idx][:, None], (scene.shininess[idx] * 128.0)[:, None]
    # the headlight travels along the optical axis (MuJoCo: a directional light fixed in the eye frame)
    head_lambert = jnp.maximum(_rowdot(normal, camera_back), 0.0)
    head_half = camera_back - direction
    head_half = head_half / jnp.maximum(jnp.sqrt(_rowdot(head_half, head_half)), _TINY)
    head_spec = jnp.where(head_lambert > 0, jnp.power(jnp.maximum(_rowdot(normal, head_half), 0.0), exponent), 0.0)
    diffuse_sum = light.ambient + light.headlight_diffuse * head_lambert
    specular_sum = light.headlight_specular * spec_strength * head_spec
    shadow_origin = points + _SHADOW_BIAS_M * normal
    for i in range(light.num_lights):
        axis = light.direction[i][None] / jnp.sqrt(_dot(light.direction[i], light.direction[i]))
        if light.is_point[i]:
            to_light = light.position[i] - points
            dist = jnp.sqrt(_rowdot(to_light, to_light))
            to_light, t_max = to_light / jnp.maximum(dist, _TINY), dist[:, 0]
            a0, a1, a2 = light.attenuation[i, 0], light.attenuation[i, 1], light.attenuation[i, 2]
            cos_axis = -_rowdot(to_light, axis)
            in_cone = cos_axis >= light.spot_cos_cutoff[i]
            cone = jnp.where(light.spot_cos_cutoff[i] < -1.0, 1.0,
                             jnp.where(in_cone, jnp.power(jnp.maximum(cos_axis, 0.0), light.spot_exponent[i]), 0.0))
            strength = cone / jnp.maximum(a0 + (a1 + a2 * dist) * dist, _TINY)
        else:  # one direction for every pixel: (1, 3)
            to_light, t_max, strength = -axis, jnp.inf, 1.0
        lambert = jnp.maximum(_rowdot(normal, to_light), 0.0)
        half = to_light - direction
        half = half / jnp.maximum(jnp.sqrt(_rowdot(half, half)), _TINY)
        n_dot_h = jnp.maximum(_rowdot(normal, half), 0.0)
        spec = jnp.where(lambert > 0, spec_strength * jnp.power(n_dot_h, exponent), 0.0)
        lit = jnp.ones_like(lambert)
        if shadows:
            t_block, _ = _nearest(scene, pos, mat, shadow_origin, to_light, 0.0, visible=visible, with_index=False,
                                  skip_planes=True)
            blocked = (t_block < t_max) & light.cast_shadow[i]
            lit = jnp.where(blocked[:, None], 0.0, 1.0)
        diffuse_sum = diffuse_sum + light.diffuse[i] * (lambert * lit * strength)
        specular_sum = specular_sum + light.specular[i] * (spec * lit * strength)
    emission = scene.emission[idx][:, None]
    colour = base * (diffuse_sum + emission) + specular_sum
    return jnp.where(hit[:, None], colour, scene.background)


def quantize(colour):
    """float RGB in [0, 1] -> uint8, round half up after clamping."""
    return jnp.floor(jnp.clip(colour, 0.0, 1.0) * 255.0 + 0.5).astype(jnp.uint8)


DEFAULT_PIXELS_PER_PASS = 4096


def render_camera(scene: RenderScene, geom_xpos, geom_xmat, cam_pos, cam_xmat, *, fovy_deg, height: int, width: int,
                  light: Light | None = None, geom_rgba=None, shadows: bool = True,
                  pixels_per_pass: int | None = DEFAULT_PIXELS_PER_PASS, supersample: int = 1):
    """RGB image (height, width, 3) uint8 of one camera of one world.

    geom_xpos (ngeom, 3), geom_xmat (ngeom, 3, 3) or (ngeom, 9): poses of every model geom (mjx/MjData
    fields). cam_pos (3,), cam_xmat (3, 3) or (9,): the camera frame (looks along -z, +y up). fovy_deg:
    vertical field of view. light: ``Light`` (default ``Light.directional()``). geom_rgba: (ngeom, 4) colour
    override (e.g. a randomised ``mjx.Model.geom_rgba``), else the scene's colours; alpha 0 hides a geom
    (no pixel, no shadow), any other alpha draws it opaque. shadows: cast one shadow
    ray per pixel per light (about doubles the cost). pixels_per_pass: the image is traced in sequential
    passes of this many pixels (``lax.map``), which bounds the working memory (about 230 bytes per ray in
    flight, times the vmapped worlds) without changing any pixel; None traces all pixels at once (passes
    count rays, i.e. supersampled pixels). supersample: s traces s x s rays per pixel and averages them
    (anti-aliased edges, s**2 times the cost). Pure; ``jit`` with height/width/shadows/pixels_per_pass/
    supersample static and ``vmap`` over worlds.
    """
    if height <= 0 or width <= 0:
        raise RenderError(f"image size must be positive, got height={height}, width={width}")
    light = Light.directional() if light is None else light
    if not isinstance(light, Light):
        raise RenderError(f"light must be a jaxact.sim.render.Light, got {type(light).__name__}; build one from "
                          f"model light fields with Light.from_model(mj_model, light_dir=..., light_diffuse=...)")
    pos, mat = _drawn_poses(scene, geom_xpos, geom_xmat)
    if geom_rgba is None:
        rgba_drawn = scene.rgba
    else:
        geom_rgba = jnp.asarray(geom_rgba, jnp.float32)
        if geom_rgba.shape != (scene.ngeom, 4):
            raise RenderError(f"geom_rgba has shape {geom_rgba.shape}; expected ({scene.ngeom}, 4), one RGBA per "
                              f"model geom")
        rgba_drawn = geom_rgba[np.asarray(scene.geom_ids)]
    visible = rgba_drawn[:, 3] > 0
    if supersample < 1:
        raise RenderError(f"supersample must be a positive number of samples per pixel side, got {supersample}")
    if pixels_per_pass is not None and pixels_per_pass <= 0:
        raise RenderError(f"pixels_per_pass must be positive or None, got {pixels_per_pass}")
    origin = jnp.asarray(cam_pos, jnp.float32).reshape(1, 3)
    camera_back = jnp.asarray(cam_xmat, jnp.float32).reshape(3, 3)[:, 2].reshape(1, 3)
    # the centres of a grid `supersample` times finer are the stratified sub-samples of each pixel
    fine_height, fine_width = height * supersample, width * supersample
    direction = camera_rays(cam_xmat, fovy_deg, fine_height, fine_width)

    def trace(direction):
        t, idx = _nearest(scene, pos, mat, origin, direction, jnp.float32(scene.znear_m), visible=visible)
        return _shade(scene, pos, mat, light, rgba_drawn, origin, direction, t, idx, shadows=shadows, visible=visible,
                      camera_back=camera_back)

    num_rays = fine_height * fine_width
    if pixels_per_pass is None or pixels_per_pass >= num_rays:
        colour = trace(direction)
    else:
        num_passes = -(-num_rays // pixels_per_pass)
        pass_size = -(-num_rays // num_passes)  # balanced passes, padding under one pass
        padded = jnp.concatenate([direction, jnp.broadcast_to(direction[:1], (num_passes * pass_size - num_rays, 3))])
        colour = jax.lax.map(trace, padded.reshape(num_passes, pass_size, 3)).reshape(-1, 3)[:num_rays]
    if supersample == 1:
        return quantize(colour).reshape(height, width, 3)
    # box filter, summed in a fixed order (clamped per sample first, as a display would)
    blocks = jnp.clip(colour, 0.0, 1.0).reshape(height, supersample, width, supersample, 3)
    total = None
    for i in range(supersample):
        for j in range(supersample):
            total = blocks[:, i, :, j] if total is None else total + blocks[:, i, :, j]
    return quantize(total * (1.0 / supersample ** 2))


def render_cameras(scene: RenderScene, mjx_model, mjx_data, camera_ids: Sequence[int | str], height: int, width: int,
                   light: Light | None = None, geom_rgba=None, *, shadows: bool = True,
                   pixels_per_pass: int | None = DEFAULT_PIXELS_PER_PASS, supersample: int = 1):
    """Images (C, height, width, 3) uint8 of the given cameras (ids or names, static) of one world.

    Reads ``geom_xpos``, ``geom_xmat``, ``cam_xpos``, ``cam_xmat`` from ``mjx_data`` (an ``mjx.Data`` or
    ``mujoco.MjData``) and ``cam_fovy`` from ``mjx_model`` (``mjx.Model`` or ``mujoco.MjModel``).
    ``geom_rgba`` (ngeom, 4) overrides colours, e.g. ``mjx_model.geom_rgba`` after colour randomisation.
    """
    if len(camera_ids) == 0:
        raise RenderError("camera_ids is empty: name at least one camera")
    cam_xmat = jnp.asarray(mjx_data.cam_xmat).reshape(-1, 3, 3)
    images = []
    for camera in camera_ids:
        cam = scene.camera_id(camera)
        images.append(render_camera(scene, mjx_data.geom_xpos, mjx_data.geom_xmat, mjx_data.cam_xpos[cam],
                                    cam_xmat[cam], fovy_deg=mjx_model.cam_fovy[cam], height=height, width=width,
                                    light=light, geom_rgba=geom_rgba, shadows=shadows,
                                    pixels_per_pass=pixels_per_pass, supersample=supersample))
    return jnp.stack(images)
