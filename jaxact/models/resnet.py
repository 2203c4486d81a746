"""ResNet-18 in Flax linen (NHWC) with frozen BatchNorm, as LeRobot's ACT backbone, and torchvision weights.

The network is torchvision's ``resnet18`` up to ``layer4`` (no avgpool / fc), with every BatchNorm replaced by
``FrozenBatchNorm2d`` (``y = x * scale + shift``, ``scale = weight * rsqrt(running_var + 1e-5)``,
``shift = bias - running_mean * scale``). All paddings are explicit and equal torch's (``"SAME"`` pads
asymmetrically at stride 2 and would not).

Variables live in two collections:

* ``"params"``: the conv kernels (trainable), ``(kh, kw, in, out)``.
* ``"constants"`` (:data:`CONSTANTS`): the four FrozenBN buffers per norm layer, under their torch names
  (``weight``, ``bias``, ``running_mean``, ``running_var``). They are never trained: pass them to ``apply``
  beside the params and keep them out of the optimizer.

Usage::

    model = ResNet18()
    variables = torchvision_io.load_torchvision_resnet18("resnet18-f37072fd.pth")   # jaxact.models.torchvision_io
    features = model.apply(variables, images)     # (N, H, W, 3) float, ImageNet-normalised -> (N, H/32, W/32, 512)
"""

from __future__ import annotations

import functools
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

__all__ = [
    "CONSTANTS",
    "FROZEN_BN_EPS",
    "FrozenBatchNorm",
    "BasicBlock",
    "ResNet18",
    "conv_frozen_bn",
    "max_pool_3x3_s2",
    "RESNET18_STAGES",
    "init_resnet18",
    "feature_map_size",
]

CONSTANTS = "constants"
FROZEN_BN_EPS = 1e-5
# (stage name, output channels, stride of the stage's first block); two BasicBlocks per stage.
RESNET18_STAGES = (("layer1", 64, 1), ("layer2", 128, 2), ("layer3", 256, 2), ("layer4", 512, 2))
BN_BUFFERS = ("weight", "bias", "running_mean", "running_var")

# torchvision's conv init: kaiming_normal_(mode="fan_out", nonlinearity="relu"), an untruncated normal.
_conv_init = nn.initializers.variance_scaling(2.0, "fan_out", "normal")  # jax "normal" is untruncated


class FrozenBatchNorm(nn.Module):
    """torchvision's ``FrozenBatchNorm2d`` over the last (channel) axis; its buffers are in ``"constants"``."""

    eps: float = FROZEN_BN_EPS
    dtype: Any = jnp.float32

    @nn.compact
    def affine(self, channels: int) -> tuple[jax.Array, jax.Array]:
        """(scale, shift), (channels,) float32: ``y = x * scale + shift``, in torch's op order."""
        init = {"weight": jnp.ones, "bias": jnp.zeros, "running_mean": jnp.zeros, "running_var": jnp.ones}
        buffers = {name: self.variable(CONSTANTS, name, init[name], (channels,), jnp.float32).value.astype(jnp.float32)
                   for name in BN_BUFFERS}
        scale = buffers["weight"] * jax.lax.rsqrt(buffers["running_var"] + self.eps)
        shift = buffers["bias"] - buffers["running_mean"] * scale
        return scale, shift

    def __call__(self, x: jax.Array) -> jax.Array:
        scale, shift = self.affine(x.shape[-1])
        return x * scale.astype(self.dtype) + shift.astype(self.dtype)


def conv_frozen_bn(x: jax.Array, features: int, kernel: int, stride: int, padding: int, conv_name: str,
                   bn_name: str, dtype: Any = jnp.float32, param_dtype: Any = jnp.float32,
                   space_to_depth: bool = False) -> jax.Array:
    """A bias-free conv then a :class:`FrozenBatchNorm`, with the BN folded into the conv at trace time.

    Call it inside a compact ``__call__``: it declares the submodules ``conv_name`` (the kernel, at
    ``conv_name/kernel`` as ``nn.Conv`` has it, ``(kh, kw, in, out)``, trainable) and ``bn_name`` (the frozen
    buffers in ``"constants"``), so the variables keep the unfolded torchvision layout.
    ``conv(x, W) * scale + shift == conv(x, W * scale) + shift`` per output channel: the conv runs on the kernel
    scaled in float32 (then cast to ``dtype``) and the shift becomes its bias, which XLA fuses with the following
    ReLU / residual add, so there is no separate BN pass over the activation. Gradients flow through the fold.
    ``space_to_depth``: run a stride-2 conv as :func:`stride2_conv_as_space_to_depth` (the same function).
    """
    weights = _ConvKernel(features, kernel, param_dtype, name=conv_name)(x.shape[-1])
    scale, shift = FrozenBatchNorm(dtype=dtype, name=bn_name).affine(features)
    folded = (weights.astype(jnp.float32) * scale).astype(dtype)
    if space_to_depth:
        if stride != 2:
            raise ValueError(f"conv_frozen_bn({conv_name}): space_to_depth needs stride 2, got {stride}")
        return stride2_conv_as_space_to_depth(x.astype(dtype), folded, padding) + shift.astype(dtype)
    y = jax.lax.conv_general_dilated(
        x.astype(dtype), folded, window_strides=(stride, stride), padding=((padding, padding), (padding, padding)),
        dimension_numbers=("NHWC", "HWIO", "NHWC"))
    return y + shift.astype(dtype)


# Run the 7x7 / stride-2 stem conv as stride2_conv_as_space_to_depth (16 input channels instead of 3: tensor
# cores, no cuDNN channel-padding pass); False: the direct conv. Same function, float rounding aside.
STEM_SPACE_TO_DEPTH = True


def stride2_conv_as_space_to_depth(x: jax.Array, kernel: jax.Array, padding: int) -> jax.Array:
    """A k x k, stride-2 conv (NHWC x HWIO, symmetric ``padding``) computed as a ceil(k/2)-square, stride-1 conv
    over a 2 x 2 space-to-depth view of the padded input: the same products, summed in another order.

    x (N, H, W, C), kernel (k, k, C, O) -> (N, Ho, Wo, O) with Ho = (H + 2 padding - k) // 2 + 1. The 3-channel
    stem of ResNet-18 becomes a 16-channel (12 padded to a multiple of 8) conv, which tensor cores run well.
    """
    n, h, w, c = x.shape
    k, out_features = kernel.shape[0], kernel.shape[-1]
    half = (k + 1) // 2
    kernel = jnp.pad(kernel, ((0, 2 * half - k), (0, 2 * half - k), (0, 0), (0, 0)))  # (2 half, 2 half, C, O)
    kernel = kernel.reshape(half, 2, half, 2, c, out_features).transpose(0, 2, 1, 3, 4, 5)
    kernel = kernel.reshape(half, half, 4 * c, out_features)
    ho, wo = (h + 2 * padding - k) // 2 + 1, (w + 2 * padding - k) // 2 + 1
    hp, wp = 2 * (ho + half - 1), 2 * (wo + half - 1)
    x = jnp.pad(x, ((0, 0), (padding, max(hp - h - padding, 0)), (padding, max(wp - w - padding, 0)), (0, 0)))
    x = x[:, :hp, :wp]
    x = x.reshape(n, hp // 2, 2, wp // 2, 2, c).transpose(0, 1, 3, 2, 4, 5).reshape(n, hp // 2, wp // 2, 4 * c)
    extra = -(4 * c) % 8
    x = jnp.pad(x, ((0, 0), (0, 0), (0, 0), (0, extra)))
    kernel = jnp.pad(kernel, ((0, 0), (0, 0), (0, extra), (0, 0)))
    return jax.lax.conv_general_dilated(x, kernel, (1, 1), "VALID", dimension_numbers=("NHWC", "HWIO", "NHWC"))


class _ConvKernel(nn.Module):
    """Holds one conv kernel at ``<name>/kernel`` (the path ``nn.Conv`` uses) and returns it."""

    features: int
    kernel: int
    param_dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, in_features: int) -> jax.Array:
        return self.param("kernel", _conv_init, (self.kernel, self.kernel, in_features, self.features),
                          self.param_dtype)


def _max_pool_views(x: jax.Array):
    """The 9 strided (N, Ho, Wo, C) views of a 3x3 / stride-2 / pad-1 window over x, in torch's scan order."""
    n, h, w, c = x.shape
    ho, wo = (h - 1) // 2 + 1, (w - 1) // 2 + 1
    padded = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)), constant_values=-jnp.inf)
    views = [jax.lax.slice(padded, (0, di, dj, 0), (n, di + 2 * (ho - 1) + 1, dj + 2 * (wo - 1) + 1, c),
                           (1, 2, 2, 1)) for di in range(3) for dj in range(3)]
    return padded.shape, views


@jax.custom_vjp
def max_pool_3x3_s2(x: jax.Array) -> jax.Array:
    """torch's ``MaxPool2d(3, stride=2, padding=1)`` on NHWC: (N, H, W, C) -> (N, ceil(H/2), ceil(W/2), C).

    Forward as ``nn.max_pool``. The backward gives each window's gradient to its first maximum in scan order (as
    torch does), gathered per input pixel by the parity of its row and column (1, 2 or 4 windows), in elementwise
    ops XLA fuses into one kernel, instead of XLA's select-and-scatter.
    """
    return jax.lax.reduce_window(x, -jnp.inf, jax.lax.max, (1, 3, 3, 1), (1, 2, 2, 1),
                                 ((0, 0), (1, 1), (1, 1), (0, 0)))


def _max_pool_fwd(x):
    y = max_pool_3x3_s2(x)
    return y, (x, y)


def _first_max_index(x: jax.Array, y: jax.Array) -> jax.Array:
    """(N, Ho, Wo, C) int8: index 3 * di + dj of each window's first element equal to its max ``y``."""
    return _first_index_in_views(_max_pool_views(x)[1], y)


def _first_index_in_views(views, y: jax.Array) -> jax.Array:
    first = jnp.full(y.shape, 8, jnp.int8)
    for index in range(7, -1, -1):
        first = jnp.where(views[index] == y, jnp.int8(index), first)
    return first


def _max_pool_bwd(residuals, g):
    x, y = residuals
    return (_max_pool_grad(_first_max_index(x, y), g, x.shape),)


def _max_pool_grad(first: jax.Array, g: jax.Array, input_shape) -> jax.Array:
    """(N, H, W, C) gradient of the input: each window's ``g`` at its element ``first`` (int8 3 * di + dj; any
    other value, e.g. 9, sends nothing)."""
    zero = jnp.zeros((), g.dtype)

    def part(di, dj, shift_rows=False, shift_cols=False):
        """Gradient each window sends to its (di, dj) element, at (N, Ho, Wo, C); shifted by one window."""
        picked = jnp.where(first == 3 * di + dj, g, zero)
        if shift_rows:
            picked = jnp.pad(picked[:, 1:], ((0, 0), (0, 1), (0, 0), (0, 0)))
        if shift_cols:
            picked = jnp.pad(picked[:, :, 1:], ((0, 0), (0, 0), (0, 1), (0, 0)))
        return picked

    # Input (2p + s, 2q + t) is element (di, dj) of window (p, q) with di = 1 + s, and for odd rows also element
    # di = 0 of window p + 1 (columns alike): each input gets 1, 2 or 4 terms, by the parity of its row and column.
    # Terms are added in window-element order (3 * di + dj), so low-precision sums round the same on any backend.
    even_even = part(1, 1)
    even_odd = part(1, 0, shift_cols=True) + part(1, 2)
    odd_even = part(0, 1, shift_rows=True) + part(2, 1)
    odd_odd = (part(0, 0, shift_rows=True, shift_cols=True) + part(0, 2, shift_rows=True)
               + part(2, 0, shift_cols=True) + part(2, 2))
    n, ho, wo, c = g.shape
    even_rows = jnp.stack([even_even, even_odd], axis=3).reshape(n, ho, 2 * wo, c)
    odd_rows = jnp.stack([odd_even, odd_odd], axis=3).reshape(n, ho, 2 * wo, c)
    grad = jnp.stack([even_rows, odd_rows], axis=2).reshape(n, 2 * ho, 2 * wo, c)
    return grad[:, :input_shape[1], :input_shape[2], :]


max_pool_3x3_s2.defvjp(_max_pool_fwd, _max_pool_bwd)


# The stem as ``max_pool_3x3_s2(relu(x))`` (torchvision's order), or the fused :func:`relu_max_pool_3x3_s2`.
FUSED_STEM_POOL = True


def relu_max_pool_3x3_s2(x: jax.Array) -> jax.Array:
    """``max_pool_3x3_s2(relu(x))``, the same values and the same gradient, as ``relu(max_pool_3x3_s2(x))``.

    ReLU is monotone, so pooling first gives the same values; where a window's max is positive its first maximum
    is the same element either way, and where it is not, ReLU's gradient (0 at x <= 0) sends nothing. The forward
    keeps only each window's int8 first-max index (9 where the max is not positive), so the backward reads neither
    the full-resolution ``x`` nor a ReLU mask of it.
    """
    return _relu_max_pool(x, tuple(x.shape[1:3]))


@functools.partial(jax.custom_vjp, nondiff_argnums=(1,))
def _relu_max_pool(x: jax.Array, input_hw: tuple[int, int]) -> jax.Array:
    return jnp.maximum(max_pool_3x3_s2(x), jnp.zeros((), x.dtype))


def _relu_max_pool_fwd(x, input_hw):
    # The max and the first-max index from the same 9 views, so XLA fuses them into one pass over x.
    _, views = _max_pool_views(x)
    y = functools.reduce(jnp.maximum, views)
    zero = jnp.zeros((), x.dtype)
    return jnp.maximum(y, zero), jnp.where(y > zero, _first_index_in_views(views, y), jnp.int8(9))


def _relu_max_pool_bwd(input_hw, first, g):
    return (_max_pool_grad(first, g, (g.shape[0], *input_hw)),)


_relu_max_pool.defvjp(_relu_max_pool_fwd, _relu_max_pool_bwd)


class BasicBlock(nn.Module):
    """torchvision's ``BasicBlock``: 3x3 conv (stride) -> BN -> ReLU -> 3x3 conv -> BN, + shortcut, ReLU."""

    features: int
    stride: int = 1
    downsample: bool = False
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        conv = dict(dtype=self.dtype, param_dtype=self.param_dtype)
        y = conv_frozen_bn(x, self.features, 3, self.stride, 1, "conv1", "bn1", **conv)
        y = nn.relu(y)
        y = conv_frozen_bn(y, self.features, 3, 1, 1, "conv2", "bn2", **conv)
        if self.downsample:
            x = conv_frozen_bn(x, self.features, 1, self.stride, 0, "downsample_conv", "downsample_bn", **conv)
        return nn.relu(y + x)


class ResNet18(nn.Module):
    """ResNet-18 trunk. ``(N, H, W, 3)`` normalised float images -> ``(N, ceil(H/32), ceil(W/32), 512)`` layer4 map.

    ``dtype`` is the compute dtype (e.g. ``jnp.bfloat16`` for mixed precision); params stay ``param_dtype``.
    """

    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, images: jax.Array) -> jax.Array:
        if images.ndim != 4 or images.shape[-1] != 3:
            raise ValueError(f"ResNet18 expects (N, H, W, 3) images, got shape {images.shape}")
        x = images.astype(self.dtype)
        x = conv_frozen_bn(x, 64, 7, 2, 3, "conv1", "bn1", self.dtype, self.param_dtype,
                           space_to_depth=STEM_SPACE_TO_DEPTH)
        x = relu_max_pool_3x3_s2(x) if FUSED_STEM_POOL else max_pool_3x3_s2(nn.relu(x))
        in_features = 64
        for stage, features, stride in RESNET18_STAGES:
            for index in range(2):
                block_stride = stride if index == 0 else 1
                x = BasicBlock(
                    features,
                    stride=block_stride,
                    downsample=index == 0 and (block_stride != 1 or in_features != features),
                    dtype=self.dtype,
                    param_dtype=self.param_dtype,
                    name=f"{stage}_{index}",
                )(x)
                in_features = features
        return x


def feature_map_size(height: int, width: int) -> tuple[int, int]:
    """(H', W') of the layer4 map for an (H, W) input (conv1, maxpool and three stride-2 stages)."""

    def out(n: int, kernel: int, stride: int, pad: int) -> int:
        return (n + 2 * pad - kernel) // stride + 1

    h, w = out(height, 7, 2, 3), out(width, 7, 2, 3)
    h, w = out(h, 3, 2, 1), out(w, 3, 2, 1)
    for _ in range(3):
        h, w = out(h, 3, 2, 1), out(w, 3, 2, 1)
    return h, w


def init_resnet18(rng: jax.Array, image_shape: tuple[int, int] = (64, 64)) -> dict:
    """Random torchvision-style init: ``{"params": ..., "constants": ...}`` (BN buffers at torch's defaults)."""
    return ResNet18().init(rng, jnp.zeros((1, *image_shape, 3), jnp.float32))
