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

Everything is a pure function of explicit variables ``{"params": ..., "constants": ...}`` (FrozenBN buffers in
``"constants"``, never trained). The model computes in the dtype of its parameters, so casting the parameters to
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
import numpy as np

from jaxact.features import ACTION, ACTION_IS_PAD, CAMERA_TOP, CAMERA_WRIST, IMAGENET_MEAN, IMAGENET_STD, OBS_STATE
from jaxact.features import camera_name
from jaxact.models.policy import (
    Execution,
    Policy,
    PolicyError,
    PolicySpec,
    dataclass_from_dict,
    normalize_mean_std,
    prepare_observation,
    register_policy_builder,
    unnormalize_mean_std,
)
from jaxact.models.resnet import CONSTANTS, ResNet18, load_torchvision_resnet18

__all__ = ["BCConfig", "BC", "TinyEncoder", "BCHead", "bc_init", "bc_apply", "bc_loss", "bc_loss_fn", "bc_chunk",
           "make_bc_policy", "MODEL_TYPE"]

MODEL_TYPE = "bc"
BACKBONES = ("resnet18", "tiny")


@dataclasses.dataclass(frozen=True)
class BCConfig:
    """The study's BC (defaults) or its chunked variant (``chunk_size`` > 1).

    backbone: "resnet18" (the study's) or "tiny" (a 2-conv encoder for CPU tests; ``tiny_features`` wide).
    pretrained_backbone: a local torchvision ResNet-18 file (``resnet18-f37072fd.pth`` or ``.safetensors``) that
        initialises both encoders; None keeps torchvision's random init. Nothing is downloaded.
    image_size: (height, width) the encoders see; other input sizes are resized bilinearly inside the model.
    chunk_size: K actions predicted per call. n_action_steps: actions executed from each chunk (queue).
    ema_alpha: EMA smoothing of executed actions at inference (None: off).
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

    def __post_init__(self):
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

    def spec(self) -> PolicySpec:
        return PolicySpec(self.image_keys, self.state_dim, self.action_dim, self.chunk_size)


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
                feature_map = ResNet18(dtype=self.dtype, name=name)(images[key])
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


def _compute_dtype(variables) -> Any:
    """The model computes in its parameters' dtype (float32, or bfloat16 when the train step casts them)."""
    return jax.tree_util.tree_leaves(variables["params"])[0].dtype


def _model_inputs(config: BCConfig, norm_stats, obs, dtype):
    """Prepared observations (state float32 raw, images float [0, 1]) -> normalised model inputs in ``dtype``."""
    mean = jnp.asarray(IMAGENET_MEAN, jnp.float32)
    std = jnp.asarray(IMAGENET_STD, jnp.float32)
    images = {}
    for key in config.image_keys:
        image = obs[key]
        if tuple(image.shape[1:3]) != config.image_size:
            image = jax.image.resize(image, (image.shape[0], *config.image_size, 3), method="bilinear")
        images[key] = ((image - mean) / std).astype(dtype)
    state = normalize_mean_std(obs[OBS_STATE], norm_stats[OBS_STATE]).astype(dtype)
    return images, state


def _check_norm_stats(config: BCConfig, norm_stats) -> None:
    for key in (OBS_STATE, ACTION):
        if key not in norm_stats or "mean" not in norm_stats[key] or "std" not in norm_stats[key]:
            raise PolicyError(f"BC needs norm stats 'mean' and 'std' for {key!r}; got features {sorted(norm_stats)}")
    for key, width in ((OBS_STATE, config.state_dim), (ACTION, config.action_dim)):
        shape = np.shape(norm_stats[key]["mean"])
        if shape != (width,):
            raise PolicyError(f"norm stats for {key!r} have shape {shape}; BCConfig expects ({width},)")


@functools.lru_cache(maxsize=8)
def _compiled_init(config: BCConfig, head_only: bool):
    """One compiled init per config (eager init would compile every initializer separately)."""
    if head_only:  # the encoders come from a file: drawing ~11M random weights per encoder would be wasted
        features = jnp.zeros((1, len(config.image_keys) * config.feature_dim + config.state_dim), jnp.float32)
        return jax.jit(lambda key: BCHead(config).init(key, features))
    images = {key: jnp.zeros((1, *config.image_size, 3), jnp.float32) for key in config.image_keys}
    state = jnp.zeros((1, config.state_dim), jnp.float32)
    return jax.jit(lambda key: BC(config).init(key, images, state))


def bc_init(rng: jax.Array, config: BCConfig) -> dict:
    """Variables {"params", "constants"?}; both ResNet encoders get ``config.pretrained_backbone`` if set."""
    if config.pretrained_backbone is None:
        return dict(_compiled_init(config, False)(rng))
    if config.backbone != "resnet18":
        raise PolicyError("BCConfig.pretrained_backbone needs backbone='resnet18'")
    pretrained = load_torchvision_resnet18(config.pretrained_backbone)
    variables = {"params": {"head": _compiled_init(config, True)(rng)["params"]}, CONSTANTS: {}}
    for key in config.image_keys:  # one copy per camera: the encoders are trained separately
        name = f"backbone_{camera_name(key)}"
        variables["params"][name] = jax.tree_util.tree_map(jnp.array, pretrained["params"])
        variables[CONSTANTS][name] = jax.tree_util.tree_map(jnp.array, pretrained[CONSTANTS])
    return variables


def bc_apply(variables, config: BCConfig, norm_stats, obs, *, train: bool = False, rng: jax.Array | None = None):
    """Normalised action predictions (B, K, A) float32 for prepared observations (see ``prepare_observation``)."""
    dtype = _compute_dtype(variables)
    images, state = _model_inputs(config, norm_stats, obs, dtype)
    rngs = {"dropout": rng} if train else None
    return BC(config, dtype=dtype).apply(variables, images, state, train=train, rngs=rngs).astype(jnp.float32)


def bc_chunk(variables, config: BCConfig, norm_stats, obs) -> jax.Array:
    """(B, K, A) raw-unit actions (eval mode) for prepared observations."""
    normalised = bc_apply(variables, config, norm_stats, obs, train=False)
    return unnormalize_mean_std(normalised, norm_stats[ACTION])


def bc_loss(variables, batch, rng, config: BCConfig, norm_stats, train: bool = True):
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
    obs = prepare_observation(batch, config.spec())
    predicted = bc_apply(variables, config, norm_stats, obs, train=train, rng=rng)
    target = normalize_mean_std(actions, norm_stats[ACTION])
    weight = valid[..., None].astype(jnp.float32)
    count = jnp.maximum(weight.sum() * config.action_dim, 1.0)
    mse = jnp.sum(jnp.square(predicted - target) * weight) / count
    raw = unnormalize_mean_std(predicted, norm_stats[ACTION])
    mae = jnp.sum(jnp.abs(raw - actions) * weight) / count
    return mse, {"loss": mse, "mse": mse, "mae": mae}


def bc_loss_fn(config: BCConfig, norm_stats):
    """``loss_fn(variables, batch, rng, train) -> (loss, metrics)`` for ``jaxact.models.train``."""
    _check_norm_stats(config, norm_stats)
    stats = {key: {k: np.asarray(norm_stats[key][k], np.float32) for k in ("mean", "std")} for key in (OBS_STATE, ACTION)}

    def loss_fn(variables, batch, rng, train):
        return bc_loss(variables, batch, rng, config, stats, train=train)

    return loss_fn


def make_bc_policy(config: BCConfig, variables, norm_stats, execution: Execution | None = None) -> Policy:
    """A ``Policy`` (raw units in and out) for trained BC variables; default execution: ``config.execution()``."""
    _check_norm_stats(config, norm_stats)
    stats = {key: {k: np.asarray(norm_stats[key][k], np.float32) for k in ("mean", "std")} for key in (OBS_STATE, ACTION)}

    def chunk_fn(params, obs):
        return bc_chunk(params, config, stats, obs)

    return Policy(
        chunk_fn,
        variables,
        config.spec(),
        execution if execution is not None else config.execution(),
        model_type=MODEL_TYPE,
        model_config=config,
        norm_stats=norm_stats,
    )


def _build_from_saved(model_config: dict, params, norm_stats, execution: Execution) -> Policy:
    return make_bc_policy(dataclass_from_dict(BCConfig, model_config, source="bc model_config"), params, norm_stats,
                          execution)


register_policy_builder(MODEL_TYPE, _build_from_saved)
