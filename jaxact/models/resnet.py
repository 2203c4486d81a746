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

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from jaxact.models.kernels import KernelConfig
from jaxact.models.kernels.conv import stride2_conv_as_space_to_depth
from jaxact.models.kernels.pooling import max_pool_3x3_s2, relu_max_pool_3x3_s2

__all__ = [
    "CONSTANTS",
    "FROZEN_BN_EPS",
    "FrozenBatchNorm",
    "BasicBlock",
    "ResNet18",
    "conv_frozen_bn",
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
    ``space_to_depth``: run a stride-2 conv as ``kernels.conv.stride2_conv_as_space_to_depth`` (the same
    function).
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


class _ConvKernel(nn.Module):
    """Holds one conv kernel at ``<name>/kernel`` (the path ``nn.Conv`` uses) and returns it."""

    features: int
    kernel: int
    param_dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, in_features: int) -> jax.Array:
        return self.param("kernel", _conv_init, (self.kernel, self.kernel, in_features, self.features),
                          self.param_dtype)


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
    ``kernels``: how the stem runs (``stem_conv``, ``stem_pool``; the same function either way).
    """

    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32
    kernels: KernelConfig = KernelConfig()

    @nn.compact
    def __call__(self, images: jax.Array) -> jax.Array:
        if images.ndim != 4 or images.shape[-1] != 3:
            raise ValueError(f"ResNet18 expects (N, H, W, 3) images, got shape {images.shape}")
        x = images.astype(self.dtype)
        x = conv_frozen_bn(x, 64, 7, 2, 3, "conv1", "bn1", self.dtype, self.param_dtype,
                           space_to_depth=self.kernels.stem_conv == "space_to_depth")
        x = relu_max_pool_3x3_s2(x) if self.kernels.stem_pool == "fused" else max_pool_3x3_s2(nn.relu(x))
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
