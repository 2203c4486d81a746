"""A small, fast visuomotor policy for CPU training: conv encoders with spatial-softmax keypoints and an MLP
predicting an action chunk.

Architecture (``SmallCNNConfig()`` defaults):

- one encoder per camera (not shared): images as float in [-0.5, 0.5], during training randomly shifted by up to
  ``shift_px`` pixels (edge padding, then a random crop back to the input size, one offset per sample and
  camera); then the conv stack ``channels`` (3x3 convs, stride 2 on the first two, GroupNorm + ReLU after each),
  a 1x1 conv to ``keypoints`` maps and a spatial softmax -> the expected (x, y) of each map in [-1, 1]
  (2 * keypoints features), as robomimic's and Diffusion Policy's visual encoders use;
- head: [keypoints of every camera; normalised state] -> (Dense -> ReLU) per ``hidden_dims`` -> Dense K*A,
  reshaped to (B, K, A), K = ``chunk_size``;
- L1 loss on mean/std-normalised actions (the training split's statistics), masked by ``action_is_pad``; the
  metric ``mae`` is the mean absolute error in raw units (degrees, gripper 0-100) over the valid entries;
- inference: the chunk executed as a queue of ``n_action_steps`` actions, or, with ``temporal_ensemble_coeff``
  set, ACT's temporal ensembling (a prediction every step).

The model interface (the same as every jaxact model module, :mod:`jaxact.models.registry`)::

    variables = with_norm_stats(init(rng, config), dataset_norm_stats(loader.norm_stats, config))
    loss, metrics = loss(variables, batch, rng, train, config=config)
    chunk = chunk(variables, obs, config=config)       # (B, K, A) raw units

Everything is a pure function of explicit variables ``{"params", "norm_stats"}``; the model computes in the
dtype of its parameters.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Mapping
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from jaxact.features import ACTION, ACTION_IS_PAD, CAMERA_TOP, CAMERA_WRIST, OBS_STATE, camera_name
from jaxact.models.kernels import KernelConfig
from jaxact.models.normalize import (normalize, params_dtype, state_action_stats, stats_of, unit_float_image,
                                     unnormalize, without_norm_stats)
from jaxact.models.policy import Execution, PolicyError

__all__ = ["MODEL_TYPE", "Config", "SmallCNNConfig", "SmallCNN", "KeypointEncoder", "SpatialSoftmax",
           "random_shift", "init", "apply", "loss", "chunk", "dataset_norm_stats", "execution", "camera_sizes",
           "config_for_dataset", "resolve_kernels"]

MODEL_TYPE = "small_cnn"


@dataclasses.dataclass(frozen=True)
class SmallCNNConfig:
    """A small conv + spatial-softmax policy predicting ``chunk_size`` actions.

    image_size: (height, width) the encoders see; other input sizes are resized bilinearly inside the model.
    channels: widths of the 3x3 convs (the first two stride 2). groups: GroupNorm groups (each width divisible).
    keypoints: spatial-softmax maps per camera (2 * keypoints features each).
    hidden_dims: the MLP head's widths. chunk_size: K actions predicted per call.
    n_action_steps: actions executed from each chunk (queue); temporal_ensemble_coeff: ACT's ensembling instead
        (needs n_action_steps = 1). shift_px: random-shift augmentation in training (0: off).
    kernels: unused (this model runs no ResNet stem or attention); kept so every config names its kernels.
    """

    image_keys: tuple[str, ...] = (CAMERA_TOP, CAMERA_WRIST)
    state_dim: int = 6
    action_dim: int = 6
    image_size: tuple[int, int] = (72, 96)
    channels: tuple[int, ...] = (32, 32, 64, 64)
    groups: int = 8
    keypoints: int = 32
    hidden_dims: tuple[int, ...] = (256, 256)
    chunk_size: int = 10
    n_action_steps: int = 5
    temporal_ensemble_coeff: float | None = None
    shift_px: int = 4
    kernels: KernelConfig = KernelConfig()

    def __post_init__(self):
        object.__setattr__(self, "kernels", KernelConfig.coerce(self.kernels, "SmallCNNConfig"))
        for name in ("image_keys", "image_size", "channels", "hidden_dims"):
            object.__setattr__(self, name, tuple(getattr(self, name)))
        object.__setattr__(self, "image_size", tuple(int(v) for v in self.image_size))
        object.__setattr__(self, "channels", tuple(int(v) for v in self.channels))
        object.__setattr__(self, "hidden_dims", tuple(int(v) for v in self.hidden_dims))
        if not self.image_keys:
            raise PolicyError("SmallCNNConfig.image_keys is empty; the model reads at least one camera")
        if len(self.image_size) != 2 or min(self.image_size) < 4:
            raise PolicyError(f"SmallCNNConfig.image_size must be (height, width) >= 4, got {self.image_size}")
        if not self.channels or any(c < 1 or c % self.groups for c in self.channels):
            raise PolicyError(f"SmallCNNConfig.channels must be widths divisible by groups={self.groups}, got "
                              f"{self.channels}")
        if self.keypoints < 1:
            raise PolicyError(f"SmallCNNConfig.keypoints must be >= 1, got {self.keypoints}")
        if self.shift_px < 0:
            raise PolicyError(f"SmallCNNConfig.shift_px must be >= 0, got {self.shift_px}")
        if self.chunk_size < 1 or not 1 <= self.n_action_steps <= self.chunk_size:
            raise PolicyError(
                f"SmallCNNConfig: need chunk_size >= 1 and 1 <= n_action_steps <= chunk_size, got chunk_size="
                f"{self.chunk_size}, n_action_steps={self.n_action_steps}")
        self.execution()  # a temporal ensemble with n_action_steps != 1 is refused here

    @classmethod
    def tiny(cls, **overrides) -> "SmallCNNConfig":
        """A very small variant for tests: 24x32 images, two narrow convs, 4 keypoints, a narrow head."""
        defaults = dict(image_size=(24, 32), channels=(8, 8), groups=4, keypoints=4, hidden_dims=(32,),
                        chunk_size=4, n_action_steps=2, shift_px=2)
        defaults.update(overrides)
        return cls(**defaults)

    def execution(self) -> Execution:
        return Execution(n_action_steps=self.n_action_steps, temporal_ensemble_coeff=self.temporal_ensemble_coeff)


class SpatialSoftmax(nn.Module):
    """(B, H, W, C) maps -> (B, 2C): the softmax-weighted mean (x, y) of each map, coordinates in [-1, 1], with a
    learned temperature."""

    @nn.compact
    def __call__(self, maps: jax.Array) -> jax.Array:
        batch, height, width, channels = maps.shape
        log_temperature = self.param("log_temperature", nn.initializers.zeros, (), jnp.float32)
        logits = maps.astype(jnp.float32).reshape(batch, height * width, channels) / jnp.exp(log_temperature)
        weights = jax.nn.softmax(logits, axis=1)  # (B, HW, C)
        ys, xs = jnp.meshgrid(jnp.linspace(-1.0, 1.0, height), jnp.linspace(-1.0, 1.0, width), indexing="ij")
        grid = jnp.stack([xs.reshape(-1), ys.reshape(-1)], axis=-1)  # (HW, 2)
        expected = jnp.einsum("bnc,nd->bcd", weights, grid)  # (B, C, 2)
        return expected.reshape(batch, 2 * channels).astype(maps.dtype)


class KeypointEncoder(nn.Module):
    """(N, H, W, 3) images in [-0.5, 0.5] -> (N, 2 * keypoints) spatial-softmax features."""

    config: SmallCNNConfig
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, images: jax.Array) -> jax.Array:
        config = self.config
        x = images.astype(self.dtype)
        for index, width in enumerate(config.channels):
            stride = 2 if index < 2 else 1
            x = nn.Conv(width, (3, 3), strides=(stride, stride), dtype=self.dtype, name=f"conv_{index}")(x)
            x = nn.relu(nn.GroupNorm(num_groups=config.groups, dtype=self.dtype, name=f"norm_{index}")(x))
        x = nn.Conv(config.keypoints, (1, 1), dtype=self.dtype, name="keypoint_maps")(x)
        return SpatialSoftmax(name="spatial_softmax")(x)


class SmallCNN(nn.Module):
    """The network on model inputs: images (B, H, W, 3) in [-0.5, 0.5] per camera, state (B, S) normalised.

    Returns normalised actions (B, K, A). Encoders are ``backbone_<camera>``.
    """

    config: SmallCNNConfig
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, images: Mapping[str, jax.Array], state: jax.Array) -> jax.Array:
        config = self.config
        features = [KeypointEncoder(config, dtype=self.dtype, name=f"backbone_{camera_name(key)}")(images[key])
                    for key in config.image_keys]
        x = jnp.concatenate([*features, state.astype(self.dtype)], axis=-1)
        for index, width in enumerate(config.hidden_dims):
            x = nn.relu(nn.Dense(width, dtype=self.dtype, name=f"dense_{index}")(x))
        x = nn.Dense(config.chunk_size * config.action_dim, dtype=self.dtype, name="action")(x)
        return x.reshape(x.shape[0], config.chunk_size, config.action_dim)


def random_shift(images: jax.Array, rng: jax.Array, shift_px: int) -> jax.Array:
    """(B, H, W, C) -> (B, H, W, C): each image edge-padded by ``shift_px`` and cropped back at a random offset
    in [0, 2 * shift_px] per axis (DrQ's random shift)."""
    if shift_px == 0:
        return images
    batch, height, width, channels = images.shape
    padded = jnp.pad(images, ((0, 0), (shift_px, shift_px), (shift_px, shift_px), (0, 0)), mode="edge")
    offsets = jax.random.randint(rng, (batch, 2), 0, 2 * shift_px + 1)

    def crop(image, offset):
        return jax.lax.dynamic_slice(image, (offset[0], offset[1], 0), (height, width, channels))

    return jax.vmap(crop)(padded, offsets)


def _model_inputs(config: SmallCNNConfig, variables, obs, dtype, rng: jax.Array | None):
    """Raw observations -> (images in [-0.5, 0.5] per camera, normalised state), shifted when ``rng`` is given."""
    images = {}
    for index, key in enumerate(config.image_keys):
        image = unit_float_image(obs[key])
        if image.ndim != 4 or image.shape[-1] != 3:
            raise PolicyError(f"obs[{key!r}] has shape {tuple(image.shape)}; SmallCNN expects (B, H, W, 3)")
        if tuple(image.shape[1:3]) != config.image_size:
            image = jax.image.resize(image, (image.shape[0], *config.image_size, 3), method="bilinear")
        if rng is not None:
            image = random_shift(image, jax.random.fold_in(rng, index), config.shift_px)
        images[key] = (image - 0.5).astype(dtype)
    state_stats = stats_of(variables, OBS_STATE, "SmallCNN", config.state_dim)
    state = normalize(jnp.asarray(obs[OBS_STATE], jnp.float32), state_stats).astype(dtype)
    return images, state


@functools.lru_cache(maxsize=8)
def _compiled_init(config: SmallCNNConfig):
    images = {key: jnp.zeros((1, *config.image_size, 3), jnp.float32) for key in config.image_keys}
    state = jnp.zeros((1, config.state_dim), jnp.float32)
    return jax.jit(lambda key: SmallCNN(config).init(key, images, state))


def init(rng: jax.Array, config: SmallCNNConfig, *, backbone: Mapping[str, Any] | None = None) -> dict:
    """Variables ``{"params"}`` drawn from ``rng``; add the statistics with ``normalize.with_norm_stats``. This
    model has no pretrained backbone (``backbone`` must be None)."""
    if backbone is not None:
        raise PolicyError("small_cnn.init: this model has no pretrained backbone; pass backbone=None")
    return dict(_compiled_init(config)(rng))


def apply(variables, obs, *, config: SmallCNNConfig, rng: jax.Array | None = None) -> jax.Array:
    """Normalised action predictions (B, K, A) float32 for raw observations; ``rng`` turns the random shift on."""
    dtype = params_dtype(variables)
    images, state = _model_inputs(config, variables, obs, dtype, rng)
    return SmallCNN(config, dtype=dtype).apply(without_norm_stats(variables), images, state).astype(jnp.float32)


def chunk(variables, obs, *, config: SmallCNNConfig) -> jax.Array:
    """(B, K, A) raw-unit actions for raw observations (images uint8 or float in [0, 1], state raw units)."""
    return unnormalize(apply(variables, obs, config=config), stats_of(variables, ACTION, "SmallCNN",
                                                                      config.action_dim))


def loss(variables, batch, rng, train: bool = True, *, config: SmallCNNConfig):
    """(loss, metrics) for a raw loader batch: L1 on normalised actions over valid (non-pad) entries, with the
    random shift when ``train``.

    batch: ``observation.state`` (B, S), ``action`` (B, K', A) with K' >= chunk_size, ``action_is_pad`` (B, K')
    (optional), images (B, H, W, 3) uint8. metrics: ``loss``, ``l1`` (normalised) and ``mae`` (raw units).
    """
    actions = jnp.asarray(batch[ACTION], jnp.float32)
    if actions.ndim != 3 or actions.shape[1] < config.chunk_size or actions.shape[2] != config.action_dim:
        raise PolicyError(
            f"batch[{ACTION!r}] has shape {tuple(actions.shape)}; SmallCNN expects (B, K >= {config.chunk_size}, "
            f"{config.action_dim}) (set the loader's action_horizon >= chunk_size)")
    actions = actions[:, : config.chunk_size]
    if ACTION_IS_PAD in batch:
        valid = ~jnp.asarray(batch[ACTION_IS_PAD], bool)[:, : config.chunk_size]
    else:
        valid = jnp.ones(actions.shape[:2], bool)
    action_stats = stats_of(variables, ACTION, "SmallCNN", config.action_dim)
    predicted = apply(variables, batch, config=config, rng=rng if train else None)
    weight = valid[..., None].astype(jnp.float32)
    count = jnp.maximum(weight.sum() * config.action_dim, 1.0)
    l1 = jnp.sum(jnp.abs(predicted - normalize(actions, action_stats)) * weight) / count
    mae = jnp.sum(jnp.abs(unnormalize(predicted, action_stats) - actions) * weight) / count
    return l1, {"loss": l1, "l1": l1, "mae": mae}


# ------------------------------------------------------------------------------------- model interface


Config = SmallCNNConfig


def dataset_norm_stats(dataset_stats: Mapping[str, Mapping[str, Any]], config: SmallCNNConfig) -> dict:
    """The statistics the model normalises with: the dataset's state and action statistics (mean/std used)."""
    return state_action_stats(dataset_stats, {OBS_STATE: config.state_dim, ACTION: config.action_dim},
                              "SmallCNNConfig", PolicyError)


def resolve_kernels(config: SmallCNNConfig, *, compute_dtype: str | None = None, devices=None,
                    strict: bool = True) -> SmallCNNConfig:
    """``config`` as it is: the model runs plain XLA convolutions on any backend."""
    del compute_dtype, devices, strict
    return config


def execution(config: SmallCNNConfig) -> Execution:
    """A queue of ``n_action_steps``, or temporal ensembling with ``temporal_ensemble_coeff``."""
    return config.execution()


def camera_sizes(config: SmallCNNConfig) -> dict[str, tuple[int, int]]:
    """{camera key: (height, width)} the encoders see: ``image_size`` for every camera (other sizes are resized
    inside the model, so this is the size to render at, not a requirement)."""
    return {key: tuple(config.image_size) for key in config.image_keys}


def config_for_dataset(base: Mapping[str, Any], overrides: Mapping[str, Any], *,
                       camera_shapes: Mapping[str, tuple[int, int]], backbone_weights=None) -> SmallCNNConfig:
    """The config for a dataset: ``base`` (state / action widths, camera keys), the cameras' size (all cameras
    must share it) as ``image_size`` unless overridden, then ``overrides``."""
    if backbone_weights is not None:
        raise PolicyError("small_cnn: this model has no pretrained backbone; drop the backbone weights file")
    fields = dict(base)
    sizes = {tuple(camera_shapes[key]) for key in fields.get("image_keys", ()) if key in camera_shapes}
    if len(sizes) == 1:
        fields["image_size"] = sizes.pop()
    fields.update(overrides)
    return SmallCNNConfig(**fields)
