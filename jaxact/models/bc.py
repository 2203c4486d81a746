"""The study's behaviour-cloning baseline and its chunked variant.

Architecture (``BCConfig()`` defaults are the study's):

- one ResNet-18 encoder per camera (not shared; torchvision trunk with frozen BatchNorm, global average pool over
  the layer4 map -> 512 features), images resized to 224x224 and ImageNet-normalised;
- head: [f_top; f_wrist; state] (512 + 512 + 6 = 1030) -> Dense 512 -> ReLU -> Dropout 0.1 -> Dense 256 -> ReLU ->
  Dropout 0.1 -> Dense K*A, reshaped to (B, K, A); K = ``chunk_size`` (1 for the study's model);
- MSE loss on mean/std-normalised actions (the dataset's training-split statistics, LeRobot's MEAN_STD with eps
  1e-8), masked by ``action_is_pad``; the metric ``mae`` is the mean absolute error in raw units (degrees,
  gripper 0-100) over the valid entries;
- inference: EMA smoothing alpha = 0.5 of the executed actions (``ema_alpha``); the chunked variant executes its
  chunk like ACT's queue (``n_action_steps``).

The model interface (the same as every jaxact model module, :mod:`jaxact.models.registry`)::

    variables = with_norm_stats(init(rng, config), dataset_norm_stats(loader.norm_stats, config))
    loss, metrics = loss(variables, batch, rng, train, config=config)
    chunk = chunk(variables, obs, config=config)       # (B, K, A) raw units

Everything is a pure function of explicit variables ``{"params", "constants", "norm_stats"}`` (FrozenBN buffers in
``"constants"``, never trained; the state / action mean and std in ``"norm_stats"``). The model computes in the dtype of its parameters, so casting the parameters to
bfloat16 (``TrainConfig(compute_dtype="bfloat16")``) gives a bfloat16 forward pass with float32 master weights.

The state is normalised with the training split's mean/std too (the study names only ImageNet image normalisation;
normalising state and targets is what LeRobot does for every policy and keeps the MSE balanced across joints).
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
from jaxact.models.normalize import (imagenet_normalize, normalize, params_dtype, state_action_stats, stats_of,
                                     unit_float_image, unnormalize, without_norm_stats)
from jaxact.models.policy import Execution, PolicyError
from jaxact.models.resnet import CONSTANTS, ResNet18

__all__ = ["MODEL_TYPE", "Config", "BCConfig", "BC", "TinyEncoder", "BCHead", "init", "apply", "loss", "chunk",
           "dataset_norm_stats", "execution", "camera_sizes", "config_for_dataset", "resolve_kernels"]

MODEL_TYPE = "bc"
BACKBONES = ("resnet18", "tiny")


@dataclasses.dataclass(frozen=True)
class BCConfig:
    """The study's BC (defaults) or its chunked variant (``chunk_size`` > 1).

    backbone: "resnet18" (the study's) or "tiny" (a 2-conv encoder for CPU tests; ``tiny_features`` wide).
    pretrained_backbone: the local torchvision ResNet-18 file (``resnet18-f37072fd.pth`` or ``.safetensors``) both
        encoders start from (``jaxact.models.registry.init_variables`` reads it; :func:`init` takes its loaded
        variables); None: torchvision's random init. Nothing is downloaded.
    image_size: (height, width) the encoders see; other input sizes are resized bilinearly inside the model.
    chunk_size: K actions predicted per call. n_action_steps: actions executed from each chunk (queue).
    ema_alpha: EMA smoothing of executed actions at inference (None: off).
    kernels: how the ResNet-18 stems run (``stem_conv``, ``stem_pool``; :class:`jaxact.models.kernels.KernelConfig`;
        BC runs no attention).
    """

    image_keys: tuple[str, ...] = (CAMERA_TOP, CAMERA_WRIST)
    state_dim: int = 6
    action_dim: int = 6
    image_size: tuple[int, int] = (224, 224)
    backbone: str = "resnet18"
    pretrained_backbone: str | None = None
    tiny_features: int = 16
    hidden_dims: tuple[int, ...] = (512, 256)
    dropout: float = 0.1
    chunk_size: int = 1
    n_action_steps: int = 1
    ema_alpha: float | None = 0.5
    kernels: KernelConfig = KernelConfig()

    def __post_init__(self):
        object.__setattr__(self, "kernels", KernelConfig.coerce(self.kernels, "BCConfig"))
        object.__setattr__(self, "image_keys", tuple(self.image_keys))
        object.__setattr__(self, "image_size", tuple(int(v) for v in self.image_size))
        object.__setattr__(self, "hidden_dims", tuple(int(v) for v in self.hidden_dims))
        if self.backbone not in BACKBONES:
            raise PolicyError(f"BCConfig.backbone must be one of {BACKBONES}, got {self.backbone!r}")
        if not self.image_keys:
            raise PolicyError("BCConfig.image_keys is empty; the study's BC reads at least one camera")
        if len(self.image_size) != 2 or min(self.image_size) < 1:
            raise PolicyError(f"BCConfig.image_size must be (height, width) >= 1, got {self.image_size}")
        if not 0.0 <= self.dropout < 1.0:
            raise PolicyError(f"BCConfig.dropout must be in [0, 1), got {self.dropout}")
        if self.chunk_size < 1 or not 1 <= self.n_action_steps <= self.chunk_size:
            raise PolicyError(
                f"BCConfig: need chunk_size >= 1 and 1 <= n_action_steps <= chunk_size, got chunk_size="
                f"{self.chunk_size}, n_action_steps={self.n_action_steps}"
            )

    @classmethod
    def study(cls, **overrides) -> "BCConfig":
        """The study's single-step BC: two ResNet-18 encoders, 224x224, 1030 -> 512 -> 256 -> 6, EMA 0.5."""
        return cls(**overrides)

    @classmethod
    def chunked(cls, chunk_size: int = 100, n_action_steps: int | None = None, **overrides) -> "BCConfig":
        """The same head predicting ``chunk_size`` future actions, executed as a queue (no EMA by default)."""
        overrides.setdefault("ema_alpha", None)
        return cls(chunk_size=chunk_size, n_action_steps=n_action_steps or chunk_size, **overrides)

    @classmethod
    def tiny(cls, **overrides) -> "BCConfig":
        """A small, fast variant for CPU tests: tiny encoders, 32x32 images, a narrow head."""
        defaults = dict(backbone="tiny", image_size=(32, 32), hidden_dims=(32, 16))
        defaults.update(overrides)
        return cls(**defaults)

    @property
    def feature_dim(self) -> int:
        """Width of one camera's feature vector (512 for ResNet-18)."""
        return 512 if self.backbone == "resnet18" else self.tiny_features

    def execution(self) -> Execution:
        """The study's execution of this model: queue of ``n_action_steps`` plus EMA ``ema_alpha``."""
        return Execution(n_action_steps=self.n_action_steps, ema_alpha=self.ema_alpha)


class TinyEncoder(nn.Module):
    """Two strided 3x3 convs + ReLU + global average pool -> (N, features). For tests only."""

    features: int = 16
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, images: jax.Array) -> jax.Array:
        x = images.astype(self.dtype)
        x = nn.relu(nn.Conv(8, (3, 3), strides=(2, 2), dtype=self.dtype, name="conv1")(x))
        x = nn.relu(nn.Conv(self.features, (3, 3), strides=(2, 2), dtype=self.dtype, name="conv2")(x))
        return x.mean(axis=(1, 2))


class BC(nn.Module):
    """The BC network on *normalised* inputs: images (B, H, W, 3) ImageNet-normalised, state (B, S) normalised.

    Returns normalised actions (B, K, A). Encoders are ``backbone_<camera>`` (so the optimizer's backbone
    learning rate applies to them).
    """

    config: BCConfig
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, images: Mapping[str, jax.Array], state: jax.Array, train: bool = False) -> jax.Array:
        config = self.config
        features = []
        for key in config.image_keys:
            name = f"backbone_{camera_name(key)}"
            if config.backbone == "resnet18":
                feature_map = ResNet18(dtype=self.dtype, kernels=config.kernels, name=name)(images[key])
                features.append(feature_map.mean(axis=(1, 2)))  # torchvision's avgpool -> (B, 512)
            else:
                features.append(TinyEncoder(config.tiny_features, dtype=self.dtype, name=name)(images[key]))
        x = jnp.concatenate([*features, state.astype(self.dtype)], axis=-1)
        return BCHead(config, dtype=self.dtype, name="head")(x, train=train)


class BCHead(nn.Module):
    """[features; state] (B, F) -> Dense -> ReLU -> Dropout per hidden width -> Dense K*A -> (B, K, A)."""

    config: BCConfig
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
        config = self.config
        for index, width in enumerate(config.hidden_dims):
            x = nn.relu(nn.Dense(width, dtype=self.dtype, name=f"dense_{index}")(x))
            x = nn.Dropout(config.dropout, deterministic=not train)(x)
        x = nn.Dense(config.chunk_size * config.action_dim, dtype=self.dtype, name="action")(x)
        return x.reshape(x.shape[0], config.chunk_size, config.action_dim)


def _model_inputs(config: BCConfig, variables, obs, dtype):
    """Raw observations (state raw units, images uint8 or float [0, 1]) -> normalised model inputs in ``dtype``."""
    images = {}
    for key in config.image_keys:
        image = unit_float_image(obs[key])
        if tuple(image.shape[1:3]) != config.image_size:
            image = jax.image.resize(image, (image.shape[0], *config.image_size, 3), method="bilinear")
        images[key] = imagenet_normalize(image).astype(dtype)
    state_stats = stats_of(variables, OBS_STATE, "BC", config.state_dim)
    state = normalize(jnp.asarray(obs[OBS_STATE], jnp.float32), state_stats).astype(dtype)
    return images, state


@functools.lru_cache(maxsize=8)
def _compiled_init(config: BCConfig, head_only: bool):
    """One compiled init per config (eager init would compile every initializer separately)."""
    if head_only:  # the encoders come from a file: drawing ~11M random weights per encoder would be wasted
        features = jnp.zeros((1, len(config.image_keys) * config.feature_dim + config.state_dim), jnp.float32)
        return jax.jit(lambda key: BCHead(config).init(key, features))
    images = {key: jnp.zeros((1, *config.image_size, 3), jnp.float32) for key in config.image_keys}
    state = jnp.zeros((1, config.state_dim), jnp.float32)
    return jax.jit(lambda key: BC(config).init(key, images, state))


def init(rng: jax.Array, config: BCConfig, *, backbone: Mapping[str, Any] | None = None) -> dict:
    """Variables ``{"params", "constants"?}``; with ``backbone`` (ResNet-18 variables ``{"params", "constants"}``,
    e.g. ``torchvision_io.load_torchvision_resnet18(config.pretrained_backbone)``) both encoders start from a copy
    of it and only the head is drawn from ``rng``. Add the statistics with ``normalize.with_norm_stats``."""
    if backbone is None:
        return dict(_compiled_init(config, False)(rng))
    if config.backbone != "resnet18":
        raise PolicyError("bc.init: a pretrained backbone needs BCConfig.backbone='resnet18'")
    variables = {"params": {"head": _compiled_init(config, True)(rng)["params"]}, CONSTANTS: {}}
    for key in config.image_keys:  # one copy per camera: the encoders are trained separately
        name = f"backbone_{camera_name(key)}"
        variables["params"][name] = jax.tree_util.tree_map(jnp.array, backbone["params"])
        variables[CONSTANTS][name] = jax.tree_util.tree_map(jnp.array, backbone[CONSTANTS])
    return variables


def apply(variables, obs, *, config: BCConfig, train: bool = False, rng: jax.Array | None = None):
    """Normalised action predictions (B, K, A) float32 for raw observations."""
    dtype = params_dtype(variables)
    images, state = _model_inputs(config, variables, obs, dtype)
    rngs = {"dropout": rng} if train else None
    return BC(config, dtype=dtype).apply(without_norm_stats(variables), images, state, train=train,
                                         rngs=rngs).astype(jnp.float32)


def chunk(variables, obs, *, config: BCConfig) -> jax.Array:
    """(B, K, A) raw-unit actions (eval mode) for raw observations (images uint8 or float in [0, 1])."""
    normalised = apply(variables, obs, config=config, train=False)
    return unnormalize(normalised, stats_of(variables, ACTION, "BC", config.action_dim))


def loss(variables, batch, rng, train: bool = True, *, config: BCConfig):
    """(loss, metrics) for a raw loader batch: MSE on normalised actions over valid (non-pad) entries.

    batch: ``observation.state`` (B, S), ``action`` (B, K', A) with K' >= chunk_size, ``action_is_pad`` (B, K')
    (optional), images (B, H, W, 3) uint8. metrics: ``loss``, ``mse`` (normalised) and ``mae`` (raw units).
    """
    actions = jnp.asarray(batch[ACTION], jnp.float32)
    if actions.ndim != 3 or actions.shape[1] < config.chunk_size or actions.shape[2] != config.action_dim:
        raise PolicyError(
            f"batch[{ACTION!r}] has shape {tuple(actions.shape)}; BC expects (B, K >= {config.chunk_size}, "
            f"{config.action_dim}) (set the loader's action_horizon >= chunk_size)"
        )
    actions = actions[:, : config.chunk_size]
    if ACTION_IS_PAD in batch:
        valid = ~jnp.asarray(batch[ACTION_IS_PAD], bool)[:, : config.chunk_size]
    else:
        valid = jnp.ones(actions.shape[:2], bool)
    action_stats = stats_of(variables, ACTION, "BC", config.action_dim)
    predicted = apply(variables, batch, config=config, train=train, rng=rng)
    target = normalize(actions, action_stats)
    weight = valid[..., None].astype(jnp.float32)
    count = jnp.maximum(weight.sum() * config.action_dim, 1.0)
    mse = jnp.sum(jnp.square(predicted - target) * weight) / count
    raw = unnormalize(predicted, action_stats)
    mae = jnp.sum(jnp.abs(raw - actions) * weight) / count
    return mse, {"loss": mse, "mse": mse, "mae": mae}


# ------------------------------------------------------------------------------------- model interface


Config = BCConfig


def dataset_norm_stats(dataset_stats: Mapping[str, Mapping[str, Any]], config: BCConfig) -> dict:
    """The statistics BC normalises with: the dataset's mean/std (and other statistics) of the state and the
    action; images use ImageNet's constants inside the model."""
    return state_action_stats(dataset_stats, {OBS_STATE: config.state_dim, ACTION: config.action_dim}, "BCConfig",
                              PolicyError)


def resolve_kernels(config: BCConfig, *, compute_dtype: str | None = None, devices=None,
                    strict: bool = True) -> BCConfig:
    """``config`` as it is: BC's kernels (the ResNet stems') have no "auto" choice and run on any backend."""
    del compute_dtype, devices, strict
    return config


def execution(config: BCConfig) -> Execution:
    """The study's execution of this model: queue of ``n_action_steps`` plus EMA ``ema_alpha``."""
    return config.execution()


def camera_sizes(config: BCConfig) -> dict[str, tuple[int, int]]:
    """{}: BC resizes every camera to ``image_size`` inside the model, so it takes images of any size."""
    return {}


def config_for_dataset(base: Mapping[str, Any], overrides: Mapping[str, Any], *,
                       camera_shapes: Mapping[str, tuple[int, int]], backbone_weights=None) -> BCConfig:
    """The config for a dataset: ``base`` (state / action widths, camera keys), then ``overrides``. BC resizes
    every camera to ``image_size`` inside, so the dataset's camera sizes do not enter; a backbone file is
    recorded as ``pretrained_backbone``."""
    del camera_shapes
    fields = dict(base)
    if backbone_weights is not None:
        fields["pretrained_backbone"] = str(backbone_weights)
    fields.update(overrides)
    return BCConfig(**fields)
