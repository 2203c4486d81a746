"""Convolution kernels: a stride-2 conv as a stride-1 conv over a space-to-depth view (the ResNet stem's).

``stride2_conv_as_space_to_depth`` computes the same function as the direct conv (float rounding aside) with
4x the input channels: ResNet-18's 3-channel 7x7/2 stem becomes a 16-channel 4x4/1 conv, which tensor cores run
well and cuDNN does not pad channel by channel (``KernelConfig.stem_conv = "space_to_depth"``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["stride2_conv_as_space_to_depth"]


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
