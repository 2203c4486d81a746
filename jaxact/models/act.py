"""ACT (Action Chunking with Transformers) in Flax linen, numerically equal to LeRobot 0.6.1's ``ACTPolicy``.

The forward pass follows LeRobot's ``policies/act/modeling_act.py`` (checked against its outputs, see
tests/models/test_lerobot_io.py): a ResNet-18 with frozen BatchNorm shared across cameras (NHWC), DETR 2-D sine
embeddings for image tokens, a CVAE encoder over ``[cls, state, actions]`` masked by ``action_is_pad``, a post-norm
transformer encoder and a decoder whose final LayerNorm is always applied, and an L1 + ``kl_weight`` * KL loss.

The model interface every jaxact model module provides (:mod:`jaxact.models.registry`)::

    variables = init(rng, config)                               # {"params", "constants"}
    variables = with_norm_stats(variables, dataset_norm_stats(loader.norm_stats, config))  # + "norm_stats"
    loss, metrics = loss(variables, batch, rng, train, config=config)
    chunk = chunk(variables, obs, config=config)                # (B, chunk_size, A) raw units

Variables: ``params`` (everything trainable), ``constants`` (what LeRobot keeps as buffers: FrozenBN statistics,
the VAE's 1-D sine table; never trained) and ``norm_stats`` (mean/std per feature, :mod:`jaxact.models.normalize`).
Batches and observations carry raw units (LeRobot keys); normalisation happens inside (LeRobot's MEAN_STD with
``+1e-8``; cameras use ImageNet statistics by default, see :func:`dataset_norm_stats`). LeRobot checkpoints are read
and written by :mod:`jaxact.models.lerobot_io`, above this module.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Mapping
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from jaxact.features import ACTION, ACTION_IS_PAD, CAMERA_TOP, CAMERA_WRIST, IMAGENET_MEAN, IMAGENET_STD, OBS_STATE
from jaxact.models.kernels import KernelConfig, attention_kernel, dropout_attention_kernel, resolve
from jaxact.models.kernels import attention
from jaxact.models.normalize import normalize, stats_of, unit_float_image, unnormalize
from jaxact.models.policy import Execution, dataclass_from_dict
from jaxact.models.resnet import CONSTANTS, ResNet18

__all__ = [
    "MODEL_TYPE",
    "Config",
    "ACTConfig",
    "ACTConfigError",
    "ACT",
    "OBS_ENV_STATE",
    "init",
    "loss",
    "chunk",
    "dataset_norm_stats",
    "execution",
    "camera_sizes",
    "config_for_dataset",
    "resolve_kernels",
    "act_apply",
    "normalize_inputs",
    "sine_table_1d",
    "sine_embedding_2d",
    "count_params",
]

MODEL_TYPE = "act"
OBS_ENV_STATE = "observation.environment_state"
LAYER_NORM_EPS = 1e-5  # torch's nn.LayerNorm default (Flax's is 1e-6)
_NORM_MODES = ("MEAN_STD", "IDENTITY")
_FEATURE_TYPES = ("VISUAL", "STATE", "ACTION", "ENV")


class ACTConfigError(ValueError):
    """An ACT config (or LeRobot config.json) with a missing, unknown or out-of-range field."""


@dataclasses.dataclass(frozen=True)
class ACTConfig:
    """ACT hyper-parameters with LeRobot 0.6.1's defaults, plus the features (LeRobot's input/output_features).

    Features: ``observation.state`` (``state_dim``), optional ``observation.environment_state``
    (``env_state_dim``, 0 = none, never normalised), cameras ``image_keys`` with ``image_shapes`` ((H, W) each,
    used only for the LeRobot config's feature shapes: the model runs at any resolution), ``action`` (``action_dim``).

    jaxact-only fields (not in LeRobot's config.json): ``l1_reduction`` ("valid": 0.6's mean over valid
    elements; "mean": <= 0.5's mean over all elements, padded ones included), ``compute_dtype`` ("float32" or
    "bfloat16": mixed precision with float32 parameters), ``kernels`` (which kernels run:
    :class:`jaxact.models.kernels.KernelConfig`, a dict in JSON; :func:`resolve_kernels` turns its "auto" choices
    into concrete ones).
    """

    # features
    state_dim: int = 6
    action_dim: int = 6
    image_keys: tuple[str, ...] = (CAMERA_TOP, CAMERA_WRIST)
    image_shapes: tuple[tuple[int, int], ...] = ((480, 640), (480, 640))
    env_state_dim: int = 0
    # LeRobot ACTConfig
    n_obs_steps: int = 1
    chunk_size: int = 100
    n_action_steps: int = 100
    normalization_mapping: tuple[tuple[str, str], ...] = (("VISUAL", "MEAN_STD"), ("STATE", "MEAN_STD"),
                                                          ("ACTION", "MEAN_STD"))
    vision_backbone: str = "resnet18"
    pretrained_backbone_weights: str | None = "ResNet18_Weights.IMAGENET1K_V1"
    replace_final_stride_with_dilation: bool = False
    pre_norm: bool = False
    dim_model: int = 512
    n_heads: int = 8
    dim_feedforward: int = 3200
    feedforward_activation: str = "relu"
    n_encoder_layers: int = 4
    n_decoder_layers: int = 1
    use_vae: bool = True
    latent_dim: int = 32
    n_vae_encoder_layers: int = 4
    temporal_ensemble_coeff: float | None = None
    dropout: float = 0.1
    kl_weight: float = 10.0
    optimizer_lr: float = 1e-5
    optimizer_weight_decay: float = 1e-4
    optimizer_lr_backbone: float = 1e-5
    # jaxact
    l1_reduction: str = "valid"
    compute_dtype: str = "float32"
    kernels: KernelConfig = KernelConfig()

    def __post_init__(self):
        object.__setattr__(self, "kernels", KernelConfig.coerce(self.kernels, "ACTConfig"))
        object.__setattr__(self, "image_keys", tuple(self.image_keys))
        object.__setattr__(self, "image_shapes", tuple(tuple(int(v) for v in s) for s in self.image_shapes))
        object.__setattr__(self, "normalization_mapping", tuple(tuple(p) for p in self.normalization_mapping))

        def fail(field: str, expected: str):
            raise ACTConfigError(f"ACTConfig.{field}={getattr(self, field)!r}: expected {expected}")

        for field in ("state_dim", "action_dim", "chunk_size", "n_action_steps", "dim_model", "n_heads",
                      "dim_feedforward", "n_encoder_layers", "n_decoder_layers", "latent_dim"):
            value = getattr(self, field)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                fail(field, "an int >= 1")
        if not isinstance(self.env_state_dim, int) or self.env_state_dim < 0:
            fail("env_state_dim", "an int >= 0 (0: no environment state)")
        if self.use_vae and (not isinstance(self.n_vae_encoder_layers, int) or self.n_vae_encoder_layers < 1):
            fail("n_vae_encoder_layers", "an int >= 1 when use_vae")
        if self.n_obs_steps != 1:
            fail("n_obs_steps", "1 (ACT reads only the current observation)")
        if self.n_action_steps > self.chunk_size:
            fail("n_action_steps", f"<= chunk_size ({self.chunk_size})")
        if self.temporal_ensemble_coeff is not None and self.n_action_steps != 1:
            fail("n_action_steps", "1 when temporal_ensemble_coeff is set (the ensembler predicts every step)")
        if self.dim_model % self.n_heads:
            fail("n_heads", f"a divisor of dim_model ({self.dim_model})")
        if self.dim_model % 4:
            fail("dim_model", "a multiple of 4 (2-D sine embedding: sin/cos for y and x)")
        if self.vision_backbone != "resnet18":
            fail("vision_backbone", "'resnet18' (the only backbone jaxact implements)")
        if self.replace_final_stride_with_dilation:
            fail("replace_final_stride_with_dilation", "False (torchvision's BasicBlock does not support dilation)")
        if self.feedforward_activation not in ("relu", "gelu"):
            # LeRobot also names "glu", but F.glu halves the width and its linear2 (F -> D) then fails.
            fail("feedforward_activation", "'relu' or 'gelu' (LeRobot's 'glu' cannot run: it halves linear2's input)")
        if not 0.0 <= self.dropout < 1.0:
            fail("dropout", "a probability in [0, 1)")
        if len(self.image_keys) != len(self.image_shapes):
            fail("image_shapes", f"one (H, W) per image key ({len(self.image_keys)} keys)")
        if len(set(self.image_keys)) != len(self.image_keys):
            fail("image_keys", "distinct keys")
        if any(len(s) != 2 or min(s) < 1 for s in self.image_shapes):
            fail("image_shapes", "(H, W) pairs of positive ints")
        if not self.image_keys and not self.env_state_dim:
            fail("image_keys", "at least one camera or an environment state (LeRobot's validate_features)")
        mapping = dict(self.normalization_mapping)
        for feature_type, mode in mapping.items():
            if feature_type not in _FEATURE_TYPES:
                fail("normalization_mapping", f"feature types among {_FEATURE_TYPES}, got {feature_type!r}")
            if mode not in _NORM_MODES:
                fail("normalization_mapping", f"modes among {_NORM_MODES} (jaxact implements these), got {mode!r}")
        if self.l1_reduction not in ("valid", "mean"):
            fail("l1_reduction", "'valid' (LeRobot >= 0.6) or 'mean' (LeRobot <= 0.5)")
        if self.compute_dtype not in ("float32", "bfloat16"):
            fail("compute_dtype", "'float32' or 'bfloat16'")

    # ---- derived ----
    @property
    def dtype(self) -> Any:
        return jnp.bfloat16 if self.compute_dtype == "bfloat16" else jnp.float32

    def norm_mode(self, feature_type: str) -> str:
        """LeRobot's mode for a feature type; types absent from the mapping (ENV by default) are IDENTITY."""
        return dict(self.normalization_mapping).get(feature_type, "IDENTITY")

    @property
    def n_1d_tokens(self) -> int:
        return 2 + (1 if self.env_state_dim else 0)

    @property
    def vae_sequence_length(self) -> int:
        return self.chunk_size + 2

    def feature_types(self) -> dict[str, str]:
        """{feature key: LeRobot feature type} for every input and output."""
        types = {OBS_STATE: "STATE"}
        if self.env_state_dim:
            types[OBS_ENV_STATE] = "ENV"
        types.update({key: "VISUAL" for key in self.image_keys})
        types[ACTION] = "ACTION"
        return types

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], source: str = "ACTConfig") -> "ACTConfig":
        try:
            return dataclass_from_dict(cls, data, source=source)
        except ACTConfigError:
            raise
        except ValueError as err:
            raise ACTConfigError(str(err)) from None


# -------------------------------------------------------------------------------------- positional tables


def sine_table_1d(num_positions: int, dim: int) -> np.ndarray:
    """The VAE encoder's fixed table (num_positions, dim): sin/cos(p / 10000^(2*(j//2)/dim)), float64 -> float32."""
    positions = np.arange(num_positions, dtype=np.float64)[:, None]
    exponents = 2 * (np.arange(dim) // 2) / dim
    angles = positions / np.power(10000.0, exponents)[None, :]
    table = angles.copy()
    table[:, 0::2] = np.sin(angles[:, 0::2])
    table[:, 1::2] = np.cos(angles[:, 1::2])
    return table.astype(np.float32)


def sine_embedding_2d(height: int, width: int, dim_model: int) -> np.ndarray:
    """DETR's 2-D table for an (H', W') feature map, row-major tokens: (H'*W', dim_model) float32.

    Channels [0, D/2) encode y, [D/2, D) encode x; positions start at 1, are divided by (n + 1e-6) and scaled by
    2*pi; channel 2k = sin(pos / f_2k), 2k+1 = cos(pos / f_2k+1), f_c = 10000^(2*(c//2)/(D/2)). float32
    arithmetic in torch's order.
    """
    half = dim_model // 2
    f32 = np.float32
    y = np.arange(1, height + 1, dtype=f32)
    x = np.arange(1, width + 1, dtype=f32)
    y = y / (f32(height) + f32(1e-6)) * f32(2 * math.pi)
    x = x / (f32(width) + f32(1e-6)) * f32(2 * math.pi)
    exponent = (f32(2) * (np.arange(half, dtype=f32) // f32(2))) / f32(half)
    inverse_frequency = np.power(f32(10000), exponent, dtype=f32)

    def encode(pos: np.ndarray) -> np.ndarray:
        angles = pos[:, None] / inverse_frequency[None, :]
        return np.stack([np.sin(angles[:, 0::2]), np.cos(angles[:, 1::2])], axis=-1).reshape(len(pos), half)

    ey, ex = encode(y), encode(x)  # (H', D/2), (W', D/2)
    table = np.concatenate(
        [np.broadcast_to(ey[:, None, :], (height, width, half)), np.broadcast_to(ex[None, :, :], (height, width, half))],
        axis=-1,
    )
    return table.reshape(height * width, dim_model).astype(f32)


# ------------------------------------------------------------------------------------------------ modules


def _torch_linear_kernel_init():
    """torch nn.Linear / Conv default weight init: U(+-1/sqrt(fan_in))."""
    return nn.initializers.variance_scaling(1.0 / 3.0, "fan_in", "uniform")


def _torch_bias_init(fan_in: int):
    return _uniform(1.0 / math.sqrt(fan_in))


def _uniform(bound: float):
    def init(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, shape, dtype, -bound, bound)

    return init


def _xavier_uniform(fan_in: int, fan_out: int):
    """xavier_uniform_ of a torch (fan_out, fan_in) matrix, for a kernel of any shape holding its entries."""
    return _uniform(math.sqrt(6.0 / (fan_in + fan_out)))


def _dense(features: int, fan_in: int, name: str | None, dtype, xavier: bool = False) -> nn.Dense:
    kernel_init = _xavier_uniform(fan_in, features) if xavier else _torch_linear_kernel_init()
    return nn.Dense(features, kernel_init=kernel_init, bias_init=_torch_bias_init(fan_in), dtype=dtype, name=name)


def _layer_norm(name: str, dtype) -> nn.LayerNorm:
    return nn.LayerNorm(epsilon=LAYER_NORM_EPS, use_fast_variance=False, dtype=dtype, name=name)


class MultiheadAttention(nn.Module):
    """torch ``nn.MultiheadAttention`` (batch-first here): separate q/k/v inputs, softmax(q k^T / sqrt(d)) v.

    ``key_mask`` (B, Lk) True = attend (the inverse of torch's key_padding_mask). Dropout on the attention
    probabilities in training. ``xavier_out``: xavier-init the output projection too (LeRobot re-initialises the
    main encoder/decoder so; the VAE encoder keeps torch's Linear default there).
    """

    dim: int
    n_heads: int
    dropout: float = 0.0
    xavier_out: bool = True
    dtype: Any = jnp.float32
    kernels: KernelConfig = KernelConfig()

    @nn.compact
    def __call__(self, query, key, value, key_mask=None, deterministic: bool = True):
        head_dim = self.dim // self.n_heads
        # torch packs [Wq; Wk; Wv] into one (3D, D) in_proj_weight and xavier-inits it as one matrix.
        in_init = _xavier_uniform(self.dim, 3 * self.dim)

        def proj(name):
            return nn.DenseGeneral((self.n_heads, head_dim), kernel_init=in_init, bias_init=nn.initializers.zeros,
                                   dtype=self.dtype, name=name)

        q = proj("query")(query)
        k = proj("key")(key)
        v = proj("value")(value)
        q = q * jnp.asarray(1.0 / math.sqrt(head_dim), q.dtype)
        if self.dropout > 0.0 and not deterministic:
            # Training: dropout on the probabilities with a hashed keep mask and a recomputing backward pass
            # (jaxact.models.kernels.attention): no stored probabilities or masks, no separate random tensor.
            seed = jax.random.bits(self.make_rng("dropout"), (2,), jnp.uint32)
            if dropout_attention_kernel(self.kernels, q, k) == "pallas":
                out = attention.flash_attention(q, k, v, key_mask, seed, self.dropout)  # Pallas, fused
            else:
                out = attention.attention(q, k, v, key_mask, seed, self.dropout)
        elif attention_kernel(self.kernels, q, k) == "cudnn":
            out = attention.cudnn_attention(q, k, v, key_mask)  # softmax statistics in float32
        else:
            out = attention.reference_attention(q, k, v, key_mask)
        # (H, hd, D) kernel holding a torch (D, D) out_proj weight: xavier, or torch's Linear default U(+-1/sqrt(D)).
        out_init = _xavier_uniform(self.dim, self.dim) if self.xavier_out else _uniform(1.0 / math.sqrt(self.dim))
        return nn.DenseGeneral(self.dim, axis=(-2, -1), kernel_init=out_init, bias_init=nn.initializers.zeros,
                               dtype=self.dtype, name="out")(out)


def _activation(name: str, x):
    return nn.relu(x) if name == "relu" else nn.gelu(x, approximate=False)  # torch's F.gelu is the exact erf form


class _HashedDropout(nn.Module):
    """``nn.Dropout``'s interface over :func:`attention.hashed_dropout` (rng stream ``"dropout"``).

    An input of more than ``attention.MAX_MASK_ELEMENTS`` (2**32 - 1; a global batch of thousands of samples)
    would wrap the mask's uint32 index: it falls back to flax's ``nn.Dropout``."""

    rate: float

    @nn.compact
    def __call__(self, x, deterministic: bool):
        if deterministic or self.rate == 0.0:
            return x
        if x.size > attention.MAX_MASK_ELEMENTS:
            return nn.Dropout(self.rate, name="wide")(x, deterministic=False)
        seed = jax.random.bits(self.make_rng("dropout"), (2,), jnp.uint32)
        return attention.hashed_dropout(x, seed, self.rate)


def _dropout(kernels: KernelConfig, rate: float, name: str | None = None) -> nn.Module:
    """The dropout layer of ACT's feed-forward and residual paths: the hashed one (``kernels.dropout="hashed"``:
    recomputed in the backward pass, nothing stored, no threefry draw) or flax's ``nn.Dropout``."""
    return _HashedDropout(rate, name=name) if kernels.dropout == "hashed" else nn.Dropout(rate, name=name)


class FeedForward(nn.Module):
    """linear2(dropout(act(linear1(x))))."""

    config: ACTConfig
    xavier: bool = True

    @nn.compact
    def __call__(self, x, deterministic: bool):
        c = self.config
        dtype = c.dtype
        hidden = _dense(c.dim_feedforward, c.dim_model, "linear1", dtype, self.xavier)(x)
        hidden = _activation(c.feedforward_activation, hidden)
        hidden = _dropout(c.kernels, c.dropout)(hidden, deterministic=deterministic)
        return _dense(c.dim_model, c.dim_feedforward, "linear2", dtype, self.xavier)(hidden)


class EncoderLayer(nn.Module):
    """LeRobot's ACTEncoderLayer (post-norm by default); ``pos`` is added to q and k, never v."""

    config: ACTConfig
    xavier: bool = True

    @nn.compact
    def __call__(self, x, pos, key_mask=None, deterministic: bool = True):
        c = self.config
        drop = lambda name: _dropout(c.kernels, c.dropout, name)
        attn = MultiheadAttention(c.dim_model, c.n_heads, c.dropout, xavier_out=self.xavier, dtype=c.dtype,
                                  kernels=c.kernels, name="self_attn")
        ffn = FeedForward(c, xavier=self.xavier, name="ffn")
        norm1, norm2 = _layer_norm("norm1", c.dtype), _layer_norm("norm2", c.dtype)
        if c.pre_norm:
            u = norm1(x)
            x = x + drop("dropout1")(attn(u + pos, u + pos, u, key_mask, deterministic), deterministic=deterministic)
            x = x + drop("dropout2")(ffn(norm2(x), deterministic), deterministic=deterministic)
            return x
        h = norm1(x + drop("dropout1")(attn(x + pos, x + pos, x, key_mask, deterministic), deterministic=deterministic))
        return norm2(h + drop("dropout2")(ffn(h, deterministic), deterministic=deterministic))


class Encoder(nn.Module):
    config: ACTConfig
    num_layers: int
    xavier: bool = True

    @nn.compact
    def __call__(self, x, pos, key_mask=None, deterministic: bool = True):
        for index in range(self.num_layers):
            x = EncoderLayer(self.config, self.xavier, name=f"layers_{index}")(x, pos, key_mask, deterministic)
        if self.config.pre_norm:
            x = _layer_norm("norm", self.config.dtype)(x)
        return x


class DecoderLayer(nn.Module):
    """LeRobot's ACTDecoderLayer: self-attention over the queries, cross-attention to the memory, FFN."""

    config: ACTConfig

    @nn.compact
    def __call__(self, x, memory, query_pos, memory_pos, deterministic: bool = True):
        c = self.config
        drop = lambda name: _dropout(c.kernels, c.dropout, name)
        self_attn = MultiheadAttention(c.dim_model, c.n_heads, c.dropout, dtype=c.dtype, kernels=c.kernels,
                                       name="self_attn")
        cross_attn = MultiheadAttention(c.dim_model, c.n_heads, c.dropout, dtype=c.dtype, kernels=c.kernels,
                                        name="multihead_attn")
        ffn = FeedForward(c, name="ffn")
        norm1, norm2, norm3 = (_layer_norm(f"norm{i}", c.dtype) for i in (1, 2, 3))
        det = deterministic
        if c.pre_norm:
            u = norm1(x)
            x = x + drop("dropout1")(self_attn(u + query_pos, u + query_pos, u, None, det), deterministic=det)
            u = norm2(x)
            x = x + drop("dropout2")(cross_attn(u + query_pos, memory + memory_pos, memory, None, det),
                                     deterministic=det)
            return x + drop("dropout3")(ffn(norm3(x), det), deterministic=det)
        x = norm1(x + drop("dropout1")(self_attn(x + query_pos, x + query_pos, x, None, det), deterministic=det))
        x = norm2(x + drop("dropout2")(cross_attn(x + query_pos, memory + memory_pos, memory, None, det),
                                       deterministic=det))
        return norm3(x + drop("dropout3")(ffn(x, det), deterministic=det))


class Decoder(nn.Module):
    config: ACTConfig

    @nn.compact
    def __call__(self, x, memory, query_pos, memory_pos, deterministic: bool = True):
        for index in range(self.config.n_decoder_layers):
            x = DecoderLayer(self.config, name=f"layers_{index}")(x, memory, query_pos, memory_pos, deterministic)
        return _layer_norm("norm", self.config.dtype)(x)  # always present, post-norm included


class ACT(nn.Module):
    """The ACT network on *normalised* inputs.

    __call__(state (B, Ds), images: tuple of (B, H, W, 3) normalised camera images in ``config.image_keys`` order,
    env_state (B, De) or None, action (B, S, A) normalised or None, action_is_pad (B, S) bool or None,
    train: bool) -> (actions (B, S, A) normalised, mu (B, L) or None, log_sigma_x2 (B, L) or None).

    The VAE encoder runs only when ``train and use_vae and action is not None`` (LeRobot's ``self.training``);
    otherwise the latent is 0. Randomness: rng streams ``"dropout"`` and ``"latent"`` (the reparameterisation
    noise epsilon, (B, L); ``latent_noise`` replaces it, e.g. to replay a reference run).
    """

    config: ACTConfig

    def setup(self):
        c = self.config
        dtype = c.dtype
        d = c.dim_model
        if c.use_vae:
            self.vae_encoder = Encoder(c, c.n_vae_encoder_layers, xavier=False)
            self.vae_encoder_cls_embed = nn.Embed(1, d, embedding_init=nn.initializers.normal(1.0), dtype=dtype)
            self.vae_encoder_robot_state_input_proj = _dense(d, c.state_dim, None, dtype)
            self.vae_encoder_action_input_proj = _dense(d, c.action_dim, None, dtype)
            self.vae_encoder_latent_output_proj = _dense(2 * c.latent_dim, d, None, dtype)
            self.vae_encoder_pos_enc = self.variable(
                CONSTANTS, "vae_encoder_pos_enc", lambda: jnp.asarray(sine_table_1d(c.vae_sequence_length, d))
            )
        if c.image_keys:
            self.backbone = ResNet18(dtype=dtype, kernels=c.kernels)
            self.encoder_img_feat_input_proj = _dense(d, 512, None, dtype)
        self.encoder = Encoder(c, c.n_encoder_layers)
        self.decoder = Decoder(c)
        self.encoder_robot_state_input_proj = _dense(d, c.state_dim, None, dtype)
        if c.env_state_dim:
            self.encoder_env_state_input_proj = _dense(d, c.env_state_dim, None, dtype)
        self.encoder_latent_input_proj = _dense(d, c.latent_dim, None, dtype)
        self.encoder_1d_feature_pos_embed = nn.Embed(c.n_1d_tokens, d, embedding_init=nn.initializers.normal(1.0),
                                                     dtype=dtype)
        self.decoder_pos_embed = nn.Embed(c.chunk_size, d, embedding_init=nn.initializers.normal(1.0), dtype=dtype)
        self.action_head = _dense(c.action_dim, d, None, dtype)

    def __call__(self, state, images=(), env_state=None, action=None, action_is_pad=None, train: bool = False,
                 latent_noise=None):
        c = self.config
        dtype = c.dtype
        deterministic = not train
        batch = state.shape[0]
        if len(images) != len(c.image_keys):
            raise ValueError(f"ACT got {len(images)} camera images; the config has {len(c.image_keys)} image keys")
        if c.env_state_dim and env_state is None:
            raise ValueError(f"ACT: the config has env_state_dim={c.env_state_dim} but no {OBS_ENV_STATE} was given")
        state = state.astype(dtype)

        # ---- latent ----
        mu = log_sigma_x2 = None
        if c.use_vae and train and action is not None:
            if action_is_pad is None:
                action_is_pad = jnp.zeros(action.shape[:2], bool)
            cls = jnp.broadcast_to(self.vae_encoder_cls_embed.embedding.astype(dtype)[None], (batch, 1, c.dim_model))
            state_token = self.vae_encoder_robot_state_input_proj(state)[:, None]
            action_tokens = self.vae_encoder_action_input_proj(action.astype(dtype))
            tokens = jnp.concatenate([cls, state_token, action_tokens], axis=1)
            pos = self.vae_encoder_pos_enc.value.astype(dtype).reshape(1, c.vae_sequence_length, c.dim_model)
            key_mask = jnp.concatenate([jnp.ones((batch, 2), bool), ~action_is_pad.astype(bool)], axis=1)
            cls_out = self.vae_encoder(tokens, pos, key_mask, deterministic)[:, 0]
            latent_params = self.vae_encoder_latent_output_proj(cls_out).astype(jnp.float32)
            mu, log_sigma_x2 = latent_params[:, : c.latent_dim], latent_params[:, c.latent_dim :]
            noise = (jax.random.normal(self.make_rng("latent"), mu.shape, jnp.float32) if latent_noise is None
                     else jnp.asarray(latent_noise, jnp.float32))
            latent = mu + jnp.exp(log_sigma_x2 / 2) * noise
        else:
            latent = jnp.zeros((batch, c.latent_dim), jnp.float32)

        # ---- encoder tokens: [latent, state, (env), camera tokens row-major per camera] ----
        tokens = [self.encoder_latent_input_proj(latent.astype(dtype))[:, None],
                  self.encoder_robot_state_input_proj(state)[:, None]]
        if c.env_state_dim:
            tokens.append(self.encoder_env_state_input_proj(env_state.astype(dtype))[:, None])
        pos = [self.encoder_1d_feature_pos_embed.embedding.astype(dtype)]
        if images:
            shapes = {tuple(img.shape[1:3]) for img in images}
            if len(shapes) == 1:  # one backbone call for all cameras (the backbone has no batch coupling)
                features = self.backbone(jnp.concatenate(images, axis=0))
                per_camera = jnp.split(features, len(images), axis=0)
            else:
                per_camera = [self.backbone(img) for img in images]
            for features in per_camera:
                _, h, w, _ = features.shape
                projected = self.encoder_img_feat_input_proj(features)
                tokens.append(projected.reshape(batch, h * w, c.dim_model))
                pos.append(jnp.asarray(sine_embedding_2d(h, w, c.dim_model), dtype))
        tokens = jnp.concatenate(tokens, axis=1)
        pos = jnp.concatenate(pos, axis=0)[None]
        memory = self.encoder(tokens, pos, None, deterministic)

        queries = jnp.zeros((batch, c.chunk_size, c.dim_model), dtype)
        query_pos = self.decoder_pos_embed.embedding.astype(dtype)[None]
        decoded = self.decoder(queries, memory, query_pos, pos, deterministic)
        actions = self.action_head(decoded).astype(jnp.float32)
        return actions, mu, log_sigma_x2


def init(rng: jax.Array, config: ACTConfig, *, backbone: Mapping[str, Any] | None = None) -> dict:
    """Variables ``{"params", "constants"}`` with LeRobot's init in distribution.

    ``backbone``: ResNet-18 variables ``{"params", "constants"}`` that replace the random backbone (e.g.
    ``torchvision_io.load_torchvision_resnet18(path)``; ``config.pretrained_backbone_weights`` only names the
    torchvision weights for LeRobot's config.json). Parameter shapes do not depend on the image size, so a small
    dummy image is used. Add the statistics with :func:`jaxact.models.normalize.with_norm_stats`.
    """
    if backbone is not None and not config.image_keys:
        raise ACTConfigError("act.init: a backbone was given but the config has no cameras")
    model = ACT(config)
    batch, image_size = 1, (64, 64)
    state = jnp.zeros((batch, config.state_dim), jnp.float32)
    images = tuple(jnp.zeros((batch, *image_size, 3), jnp.float32) for _ in config.image_keys)
    env = jnp.zeros((batch, config.env_state_dim), jnp.float32) if config.env_state_dim else None
    action = jnp.zeros((batch, config.chunk_size, config.action_dim), jnp.float32)
    param_rng, dropout_rng, latent_rng = jax.random.split(rng, 3)
    variables = jax.jit(functools.partial(model.init, train=True))(
        {"params": param_rng, "dropout": dropout_rng, "latent": latent_rng}, state, images, env, action, None)
    params = dict(variables["params"])
    constants = dict(variables.get(CONSTANTS, {}))
    if backbone is not None:
        params["backbone"] = backbone["params"]
        constants["backbone"] = backbone[CONSTANTS]
    return {"params": params, CONSTANTS: constants}


def count_params(config: ACTConfig) -> int:
    """Trainable parameters of ``config`` (51,597,190 for LeRobot's default with 6-D state and action)."""
    shapes = jax.eval_shape(lambda key: init(key, config)["params"], jax.random.key(0))
    return int(sum(np.prod(leaf.shape) for leaf in jax.tree.leaves(shapes)))


# ---------------------------------------------------------------------------------------- normalisation


def _normalized(x, variables, key: str, mode: str, channels_last: bool = False):
    """LeRobot's normaliser for one feature: MEAN_STD (x - mean) / (std + 1e-8) from the variables; IDENTITY: x."""
    if mode == "IDENTITY":
        return x
    return normalize(x, stats_of(variables, key, "ACT"), channels_last=channels_last)


def normalize_inputs(variables, obs: Mapping[str, Any], *, config: ACTConfig):
    """(state, images tuple (NHWC, float in [0, 1] -> normalised), env_state or None) from raw observations.

    Images uint8 or float in [0, 1]; image statistics may be (3,), (3, 1, 1) (LeRobot's) or (1, 1, 3).
    """
    state = _normalized(jnp.asarray(obs[OBS_STATE], jnp.float32), variables, OBS_STATE, config.norm_mode("STATE"))
    images = tuple(_normalized(unit_float_image(obs[key]), variables, key, config.norm_mode("VISUAL"),
                               channels_last=True) for key in config.image_keys)
    env = None
    if config.env_state_dim:
        env = _normalized(jnp.asarray(obs[OBS_ENV_STATE], jnp.float32), variables, OBS_ENV_STATE,
                          config.norm_mode("ENV"))
    return state, images, env


def _unnormalized_action(action, variables, config: ACTConfig):
    """LeRobot's unnormaliser: x * std + mean (no epsilon)."""
    if config.norm_mode("ACTION") == "IDENTITY":
        return action
    return unnormalize(action, stats_of(variables, ACTION, "ACT"))


def dataset_norm_stats(dataset_stats: Mapping[str, Mapping[str, Any]], config: ACTConfig,
                       use_imagenet_stats: bool = True) -> dict[str, dict[str, np.ndarray]]:
    """The statistics ACT normalises with, from a dataset's (or loader's) ``{feature: {stat: array}}``.

    State and action take the dataset's mean/std; cameras take ImageNet's (shape (3, 1, 1), as LeRobot's
    ``use_imagenet_stats=True`` default writes them) unless ``use_imagenet_stats=False``. Every other statistic
    present (min, max, count, quantiles) is kept, as LeRobot's processor files keep them.
    """
    out: dict[str, dict[str, np.ndarray]] = {}
    for key, feature_type in config.feature_types().items():
        mode = config.norm_mode(feature_type)
        stats = dataset_stats.get(key)
        if feature_type == "VISUAL" and use_imagenet_stats:
            stats = dict(stats or {})
            stats["mean"] = np.asarray(IMAGENET_MEAN, np.float32).reshape(3, 1, 1)
            stats["std"] = np.asarray(IMAGENET_STD, np.float32).reshape(3, 1, 1)
        if mode == "IDENTITY":
            if stats is not None:
                out[key] = {k: np.asarray(v, np.float32) for k, v in stats.items()}
            continue
        if stats is None or "mean" not in stats or "std" not in stats:
            raise ACTConfigError(f"norm stats for {key!r} ({feature_type}, {mode}) need 'mean' and 'std'; got "
                                 f"{sorted(stats) if stats is not None else 'no entry'}")
        out[key] = {k: np.asarray(v, np.float32) for k, v in stats.items()}
        want = {"STATE": (config.state_dim,), "ACTION": (config.action_dim,), "ENV": (config.env_state_dim,)}
        size = int(np.asarray(out[key]["mean"]).size)
        expected = 3 if feature_type == "VISUAL" else want[feature_type][0]
        if size != expected or int(np.asarray(out[key]["std"]).size) != expected:
            raise ACTConfigError(f"norm stats for {key!r}: mean/std have {size} entries, expected {expected}")
    return out


# ----------------------------------------------------------------------------------------- pure functions


def act_apply(params, constants, config: ACTConfig, state, images, env_state=None, action=None, action_is_pad=None,
              train: bool = False, rng: jax.Array | None = None, latent_noise=None):
    """Run :class:`ACT` on normalised inputs; ``rng`` is required when ``train``. bfloat16 params imply
    bfloat16 compute (as ``config.compute_dtype="bfloat16"``); outputs are float32."""
    if config.compute_dtype == "float32" and params["encoder_latent_input_proj"]["kernel"].dtype == jnp.bfloat16:
        # Parameters cast to bfloat16 (jaxact.models.train's compute_dtype) mean bfloat16 compute.
        config = dataclasses.replace(config, compute_dtype="bfloat16")
    rngs = {}
    if train:
        if rng is None:
            raise ValueError("act_apply(train=True) needs an rng (dropout and the VAE's reparameterisation)")
        dropout_rng, latent_rng = jax.random.split(rng)
        # Dropout draws ~10^8 bits per default-size step: take them from XLA's RngBitGenerator ("rbg", fast on
        # GPU) seeded by the caller's key, instead of threefry. Deterministic given ``rng``.
        dropout_key = jax.random.wrap_key_data(jax.random.bits(dropout_rng, (4,), jnp.uint32), impl="rbg")
        rngs = {"dropout": dropout_key, "latent": latent_rng}
    return ACT(config).apply({"params": params, CONSTANTS: constants}, state, images, env_state, action,
                             action_is_pad, train=train, latent_noise=latent_noise, rngs=rngs)


def loss(variables, batch: Mapping[str, Any], rng: jax.Array, train: bool = True, *, config: ACTConfig,
         l1_reduction: str | None = None, latent_noise=None):
    """(loss, metrics) of a raw-unit batch, as LeRobot's ``ACTPolicy.forward``.

    variables: ``{"params", "constants", "norm_stats"}``; ``jax.grad`` of ``loss`` over ``variables["params"]``
    gives the trainable gradients. batch: ``observation.state`` (B, Ds), ``observation.images.<cam>`` (B, H, W, 3)
    uint8 or [0, 1] float, ``action`` (B, S, A), ``action_is_pad`` (B, S) bool (all False if absent),
    [``observation.environment_state``]. L1 over valid (non-padded) elements (``l1_reduction="valid"``, LeRobot
    >= 0.6: sum / max(1, A * #valid)) or the mean over all B*S*A (``"mean"``, <= 0.5); plus ``kl_weight`` * KL
    (summed over the latent, averaged over the batch) when the VAE ran (``train and use_vae``). metrics:
    ``l1_loss``, ``loss``, with the VAE ``kld_loss``, and in eval mode ``mae``: the raw-unit mean absolute error of
    the predicted chunk over valid elements (early stopping reads it). ``latent_noise`` (B, L) replaces the epsilon
    drawn from ``rng`` (to replay a reference run).
    """
    reduction = l1_reduction or config.l1_reduction
    if reduction not in ("valid", "mean"):
        raise ValueError(f"act.loss: l1_reduction={reduction!r}; expected 'valid' or 'mean'")
    state, images, env = normalize_inputs(variables, batch, config=config)
    actions = jnp.asarray(batch[ACTION], jnp.float32)
    target = _normalized(actions, variables, ACTION, config.norm_mode("ACTION"))
    if target.shape[1:] != (config.chunk_size, config.action_dim):
        raise ValueError(f"batch[{ACTION!r}] has shape {tuple(target.shape)}; expected "
                         f"(B, {config.chunk_size}, {config.action_dim})")
    is_pad = jnp.asarray(batch[ACTION_IS_PAD], bool) if ACTION_IS_PAD in batch else jnp.zeros(target.shape[:2], bool)
    predicted, mu, log_sigma_x2 = act_apply(variables["params"], variables.get(CONSTANTS, {}), config, state, images,
                                            env, target, is_pad, train=train, rng=rng, latent_noise=latent_noise)
    valid = (~is_pad)[..., None].astype(jnp.float32)
    error = jnp.abs(target - predicted) * valid
    if reduction == "valid":
        l1 = error.sum() / jnp.maximum(1.0, config.action_dim * valid.sum())
    else:
        l1 = error.mean()
    metrics = {"l1_loss": l1}
    total = l1
    if mu is not None:
        kld = (-0.5 * (1.0 + log_sigma_x2 - mu**2 - jnp.exp(log_sigma_x2))).sum(-1).mean()
        metrics["kld_loss"] = kld
        total = l1 + config.kl_weight * kld
    metrics["loss"] = total
    if not train:  # the eval pass predicts what chunk() does (latent 0, no dropout): its raw-unit error
        raw = _unnormalized_action(predicted, variables, config)
        count = jnp.maximum(1.0, valid.sum() * config.action_dim)
        metrics["mae"] = jnp.sum(jnp.abs(raw - actions) * valid) / count
    return total, metrics


def chunk(variables, obs: Mapping[str, Any], *, config: ACTConfig) -> jax.Array:
    """(B, chunk_size, A) raw-unit action chunk (eval mode: latent 0, no dropout), as LeRobot's preprocessor ->
    ``predict_action_chunk`` -> postprocessor. ``obs``: raw state (B, Ds), images (B, H, W, 3) uint8 or [0, 1]."""
    state, images, env = normalize_inputs(variables, obs, config=config)
    actions, _, _ = act_apply(variables["params"], variables.get(CONSTANTS, {}), config, state, images, env,
                              train=False)
    return _unnormalized_action(actions, variables, config)


# ------------------------------------------------------------------------------------- model interface


Config = ACTConfig


def resolve_kernels(config: ACTConfig, *, compute_dtype: str | None = None, devices=None,
                    strict: bool = True) -> ACTConfig:
    """``config`` with its "auto" kernels resolved for ``devices`` (a mesh's; default the first local device) and
    the compute dtype (``compute_dtype``, e.g. the training preset's, or ``config.compute_dtype``; bfloat16 if
    either is). Outside ``jit``; see :func:`jaxact.models.kernels.resolve`."""
    dtype = "bfloat16" if "bfloat16" in (compute_dtype, config.compute_dtype) else "float32"
    kernels, _ = resolve(config.kernels, compute_dtype=dtype, devices=devices,
                         head_dim=config.dim_model // config.n_heads, num_heads=config.n_heads,
                         dropout=config.dropout, strict=strict)
    return dataclasses.replace(config, kernels=kernels)


def execution(config: ACTConfig) -> Execution:
    """How ACT runs its chunks: the ``n_action_steps`` queue, or temporal ensembling when
    ``temporal_ensemble_coeff`` is set."""
    return Execution(n_action_steps=config.n_action_steps, temporal_ensemble_coeff=config.temporal_ensemble_coeff)


def camera_sizes(config: ACTConfig) -> dict[str, tuple[int, int]]:
    """{camera key: (height, width)} ACT was built for: its backbone's feature maps and position embeddings are
    sized for exactly these, so a policy is evaluated with cameras rendered at them."""
    return {key: tuple(shape) for key, shape in zip(config.image_keys, config.image_shapes)}


def config_for_dataset(base: Mapping[str, Any], overrides: Mapping[str, Any], *,
                       camera_shapes: Mapping[str, tuple[int, int]], backbone_weights=None) -> ACTConfig:
    """The config for a dataset: ``base`` (state / action widths, camera keys), then ``overrides``.

    ``image_shapes`` are the training image sizes ``camera_shapes``; ``n_action_steps`` follows ``chunk_size``
    unless given; ``pretrained_backbone_weights`` names torchvision's ImageNet weights when a backbone file is
    used, else None.
    """
    fields = dict(base)
    fields["image_shapes"] = tuple(tuple(camera_shapes[key]) for key in fields["image_keys"])
    fields["pretrained_backbone_weights"] = "ResNet18_Weights.IMAGENET1K_V1" if backbone_weights is not None else None
    chunk_size = int(overrides.get("chunk_size", ACTConfig.__dataclass_fields__["chunk_size"].default))
    if "n_action_steps" not in overrides and "temporal_ensemble_coeff" not in overrides:
        fields["n_action_steps"] = chunk_size
    fields.update(overrides)
    return ACTConfig(**fields)
