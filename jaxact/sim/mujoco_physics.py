"""C MuJoCo physics for ``PickPlaceEnv`` (``EnvConfig(physics="mujoco")``): ``mj_step`` on the host, called from
inside the jitted rollout through ``jax.pure_callback``.

The world's physics state travels in the pytree as float32 (``MujocoData``: ``qpos`` (nq,), ``qvel`` (nv,),
``qacc_warmstart`` (nv,), ``ctrl`` (nu,)), together with the positions the env reads after a step (bodies, the
tool site, geoms, cameras). A call loads that state into one host ``MjData`` per world in turn (after
``mj_resetData``, with the world's ``body_pos``: the bowl and the distractors), runs ``substeps`` ``mj_step``\\s
and ``mj_kinematics`` + ``mj_camlight``, and returns the new state. So a rollout is a pure function of its
inputs, as with MJX, and one program serves every world; the state is rounded to float32 between control
steps (MJX computes in float32 throughout).

On a CPU backend the callback costs no device transfer; on a 2-core CPU a physics-only rollout ran 78x MJX's
rate (a rendered evaluation batch about 4x, the renderer then dominating), and a rollout program without MJX
compiles in seconds (docs/benchmarks.md). On a GPU every control step would
be a device -> host -> device round trip: use ``"mjx"`` there (``"auto"`` does).
"""

from __future__ import annotations

import copy
import threading

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct


@struct.dataclass
class MujocoData:
    """The part of a world's ``MjData`` that the env carries and reads (float32; shapes of one world)."""

    qpos: jax.Array  # (nq,)
    qvel: jax.Array  # (nv,)
    qacc_warmstart: jax.Array  # (nv,) the solver's warm start, as mj_step leaves it
    ctrl: jax.Array  # (nu,) the servo goals in radians
    xpos: jax.Array  # (nbody, 3)
    xquat: jax.Array  # (nbody, 4) wxyz
    site_xpos: jax.Array  # (nsite, 3)
    geom_xpos: jax.Array  # (ngeom, 3)
    geom_xmat: jax.Array  # (ngeom, 3, 3)
    cam_xpos: jax.Array  # (ncam, 3)
    cam_xmat: jax.Array  # (ncam, 3, 3)


_STATE_IN = ("qpos", "qvel", "qacc_warmstart", "ctrl")


class HostPhysics:
    """Steps worlds of one ``MjModel`` in C MuJoCo from traced code.

    The model is copied (its ``body_pos`` is set per world) and, with one ``MjData``, built here, on the calling
    thread: XLA runs callbacks on its own threads, and compiling a model there is not safe. A lock serialises
    calls (the worlds of a batch split over several devices call back concurrently).
    """

    def __init__(self, mj_model: mujoco.MjModel):
        if mj_model.na or mj_model.nmocap or mj_model.nplugin:
            raise ValueError(f"HostPhysics: the model has {mj_model.na} actuator activations, {mj_model.nmocap} "
                             f"mocap bodies and {mj_model.nplugin} plugins; MujocoData carries none of them")
        self._model = copy.copy(mj_model)
        self._data = mujoco.MjData(self._model)
        self._lock = threading.Lock()
        m = self._model
        self._shapes = {"qpos": (m.nq,), "qvel": (m.nv,), "qacc_warmstart": (m.nv,), "xpos": (m.nbody, 3),
                        "xquat": (m.nbody, 4), "site_xpos": (m.nsite, 3), "geom_xpos": (m.ngeom, 3),
                        "geom_xmat": (m.ngeom, 3, 3), "cam_xpos": (m.ncam, 3), "cam_xmat": (m.ncam, 3, 3)}

    def initial_data(self, model_fields: dict[str, jax.Array], qpos: jax.Array, ctrl: jax.Array) -> MujocoData:
        """A world at rest at ``qpos`` (nq,) with servo goals ``ctrl`` (nu,), its bodies at
        ``model_fields["body_pos"]`` (nbody, 3) (the other fields are visual)."""
        zeros = jnp.zeros((self._model.nv,), jnp.float32)
        return self.advance(model_fields, MujocoData(qpos=qpos, qvel=zeros, qacc_warmstart=zeros, ctrl=ctrl,
                                                 **self._placeholders()), num_steps=0)

    def advance(self, model_fields: dict[str, jax.Array], data: MujocoData, num_steps: int) -> MujocoData:
        """``num_steps`` ``mj_step``\\s of one world (vmap for a batch) from ``data`` with its ``ctrl`` held."""
        shapes = {k: jax.ShapeDtypeStruct(s, jnp.float32) for k, s in self._shapes.items()}
        state = [jnp.asarray(getattr(data, k), jnp.float32) for k in _STATE_IN]
        out = jax.pure_callback(lambda *args: self._host_advance(int(num_steps), *args), shapes,
                                jnp.asarray(model_fields["body_pos"], jnp.float32), *state,
                                vmap_method="broadcast_all")
        return MujocoData(ctrl=state[3], **out)

    def _placeholders(self) -> dict[str, jax.Array]:
        return {k: jnp.zeros(s, jnp.float32) for k, s in self._shapes.items() if k not in _STATE_IN}

    def _host_advance(self, num_steps: int, body_pos, qpos, qvel, qacc_warmstart, ctrl) -> dict[str, np.ndarray]:
        """Host side: inputs with any leading batch shape ``L`` (vmap), outputs ``L + shape`` float32."""
        body_pos, qpos, qvel, qacc_warmstart, ctrl = (np.asarray(a) for a in (body_pos, qpos, qvel, qacc_warmstart,
                                                                                ctrl))
        lead = qpos.shape[:-1]
        worlds = int(np.prod(lead, dtype=np.int64))
        flat = [a.reshape(worlds, *a.shape[len(lead):]) for a in (body_pos, qpos, qvel, qacc_warmstart, ctrl)]
        out = {k: np.empty((worlds, *s), np.float32) for k, s in self._shapes.items()}
        m, d = self._model, self._data
        with self._lock:
            for w in range(worlds):
                m.body_pos[:] = flat[0][w]
                mujoco.mj_resetData(m, d)
                d.qpos[:], d.qvel[:], d.qacc_warmstart[:], d.ctrl[:] = flat[1][w], flat[2][w], flat[3][w], flat[4][w]
                for _ in range(num_steps):
                    mujoco.mj_step(m, d)
                mujoco.mj_kinematics(m, d)
                mujoco.mj_camlight(m, d)
                for k, shape in self._shapes.items():
                    out[k][w] = getattr(d, k).reshape(shape)
        return {k: v.reshape(*lead, *v.shape[1:]) for k, v in out.items()}


def resolve_physics(physics: str, backend: str | None = None) -> str:
    """``"auto"`` -> ``"mujoco"`` on a CPU backend (``jax.default_backend()`` unless ``backend`` is given), else
    ``"mjx"``; ``"mjx"`` and ``"mujoco"`` are returned as they are."""
    if physics != "auto":
        return physics
    return "mujoco" if (backend or jax.default_backend()) == "cpu" else "mjx"
