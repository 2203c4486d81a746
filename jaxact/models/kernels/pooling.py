"""Max-pool kernels of the ResNet stem: torch's 3x3 / stride-2 / pad-1 max-pool with a gather backward, and the
stem's ReLU + max-pool fused into one op (``KernelConfig.stem_pool``).

Both give each window's gradient to its first maximum in scan order, as torch does.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

__all__ = ["max_pool_3x3_s2", "relu_max_pool_3x3_s2"]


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
