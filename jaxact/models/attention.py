"""Softmax attention with dropout on the probabilities, memory-light in training.

LeRobot's ACT trains with ``nn.MultiheadAttention(dropout=0.1)``: dropout on the (B, H, Q, K) attention
probabilities. Written plainly (scores -> softmax -> dropout -> @ v) and differentiated by JAX, a training step
stores the float32 probabilities and the dropout mask of every layer and draws 32 random bits per probability from
RngBitGenerator; at ACT's 602 encoder tokens that is most of the step's non-convolution memory traffic.

:func:`attention` computes the same function with a hand-written VJP:

* the keep mask is a counter-based hash of (seed, flat index) — the same mask in the forward and the backward
  pass, computed inside the fusions that use it, never stored and never drawn as a separate random tensor;
* the backward pass recomputes the scores from q and k (one small GEMM) and the probabilities from the saved
  log-sum-exp, as flash attention does, so the only residuals are q, k, v, the output and a (B, H, Q) vector.

The keep decision for each probability is ``hash(seed, index) >= rate * 2**32`` with a 32-bit avalanche hash
(two rounds of the ``lowbias32`` mixer, the second keyed by the other seed word): each probability is dropped with
probability ``rate`` (to 2**-32) independently of its neighbours, as with any dropout RNG. The draws are not
torch's, as no JAX dropout's are.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import lax

__all__ = ["attention", "dropout_keep_mask", "reference_attention"]


def _mix32(x):
    """lowbias32 (Wellons): a uint32 -> uint32 avalanche mixer."""
    x = x ^ (x >> 16)
    x = x * jnp.uint32(0x7FEB352D)
    x = x ^ (x >> 15)
    x = x * jnp.uint32(0x846CA68B)
    return x ^ (x >> 16)


def dropout_keep_mask(seed: jax.Array, shape: tuple[int, ...], rate: float) -> jax.Array:
    """Bool keep mask of ``shape`` (True = keep, probability ``1 - rate``) from two uint32 seed words ``seed``
    (2,). A pure function of (seed, position): the same call gives the same mask."""
    size = 1
    for dim in shape:
        size *= dim
    if size >= 2**32:
        raise ValueError(f"dropout_keep_mask: {size} elements; at most 2**32 - 1 are indexed")
    index = jnp.zeros(shape, jnp.uint32)
    stride = 1
    for axis in reversed(range(len(shape))):
        index = index + lax.broadcasted_iota(jnp.uint32, shape, axis) * jnp.uint32(stride)
        stride *= shape[axis]
    bits = _mix32(_mix32(index ^ seed[0]) ^ seed[1])
    threshold = min(int(round(rate * 2**32)), 2**32 - 1)
    return bits >= jnp.uint32(threshold)


def _scores(q, k, key_mask):
    """(B, H, Q, K) float32 scores of q (B, Q, H, D) (already scaled) against k (B, K, H, D)."""
    scores = jnp.einsum("bqhd,bkhd->bhqk", q, k, preferred_element_type=jnp.float32)
    if key_mask is not None:
        scores = jnp.where(key_mask[:, None, None, :], scores, -jnp.inf)
    return scores


def reference_attention(q, k, v, key_mask=None, keep=None, rate: float = 0.0):
    """softmax(q k^T) v with probabilities multiplied by ``keep / (1 - rate)`` when ``keep`` (B, H, Q, K) is given;
    differentiated by JAX. q (B, Q, H, D) already scaled; k, v (B, K, H, D); key_mask (B, K) True = attend.
    Returns (B, Q, H, D) in q's dtype. The plain formulation :func:`attention` is tested against."""
    probs = jax.nn.softmax(_scores(q, k, key_mask), axis=-1)
    if keep is not None:
        probs = jnp.where(keep, probs / (1.0 - rate), 0.0)
    return jnp.einsum("bhqk,bkhd->bqhd", probs.astype(v.dtype), v, preferred_element_type=jnp.float32).astype(q.dtype)


def attention(q, k, v, key_mask=None, seed=None, rate: float = 0.0):
    """Attention with dropout ``rate`` on the probabilities (mask :func:`dropout_keep_mask` of ``seed``).

    q (B, Q, H, D) already scaled by 1/sqrt(D); k, v (B, K, H, D); key_mask (B, K) bool, True = attend (every
    row needs at least one); seed (2,) uint32, needed when ``rate > 0``. Returns (B, Q, H, D) in q's dtype.
    Softmax statistics and accumulation are float32 whatever the input dtype.
    """
    if rate > 0.0 and seed is None:
        raise ValueError("attention: dropout rate > 0 needs a seed (2 uint32 words)")
    if seed is None:
        seed = jnp.zeros((2,), jnp.uint32)
    has_mask = key_mask is not None
    if key_mask is None:
        key_mask = jnp.ones(k.shape[:2], bool)
    return _attention(q, k, v, key_mask, jnp.asarray(seed, jnp.uint32), float(rate), has_mask)


@functools.partial(jax.custom_vjp, nondiff_argnums=(5, 6))
def _attention(q, k, v, key_mask, seed, rate, has_mask):
    return _attention_fwd(q, k, v, key_mask, seed, rate, has_mask)[0]


def _probabilities(q, k, key_mask, has_mask, log_sum_exp=None):
    scores = _scores(q, k, key_mask if has_mask else None)
    if log_sum_exp is None:
        row_max = lax.stop_gradient(jnp.max(scores, axis=-1, keepdims=True))
        log_sum_exp = row_max + jnp.log(jnp.sum(jnp.exp(scores - row_max), axis=-1, keepdims=True))
    return jnp.exp(scores - log_sum_exp), log_sum_exp


def _dropped(probs, seed, rate):
    if rate == 0.0:
        return probs
    return jnp.where(dropout_keep_mask(seed, probs.shape, rate), probs * (1.0 / (1.0 - rate)), 0.0)


def _attention_fwd(q, k, v, key_mask, seed, rate, has_mask):
    probs, log_sum_exp = _probabilities(q, k, key_mask, has_mask)
    out = jnp.einsum("bhqk,bkhd->bqhd", _dropped(probs, seed, rate).astype(v.dtype), v,
                     preferred_element_type=jnp.float32).astype(q.dtype)
    return out, (q, k, v, key_mask, seed, log_sum_exp, out)


def _attention_bwd(rate, has_mask, residuals, d_out):
    q, k, v, key_mask, seed, log_sum_exp, out = residuals
    probs, _ = _probabilities(q, k, key_mask, has_mask, log_sum_exp)
    dropped = _dropped(probs, seed, rate)
    d_v = jnp.einsum("bhqk,bqhd->bkhd", dropped.astype(v.dtype), d_out, preferred_element_type=jnp.float32)
    d_dropped = jnp.einsum("bqhd,bkhd->bhqk", d_out, v, preferred_element_type=jnp.float32)
    d_probs = _dropped(d_dropped, seed, rate)
    # Softmax backward. sum_k probs * d_probs also equals <d_out, out> per (b, q, h) (flash attention's shortcut),
    # but summed this way each row of d_scores sums to 0 up to one rounding, as plain autodiff's does.
    row_dot = jnp.sum(probs * d_probs, axis=-1, keepdims=True)
    d_scores = (probs * (d_probs - row_dot)).astype(q.dtype)
    d_q = jnp.einsum("bhqk,bkhd->bqhd", d_scores, k, preferred_element_type=jnp.float32)
    d_k = jnp.einsum("bhqk,bqhd->bkhd", d_scores, q, preferred_element_type=jnp.float32)
    return d_q.astype(q.dtype), d_k.astype(k.dtype), d_v.astype(v.dtype), None, None


_attention.defvjp(_attention_fwd, _attention_bwd)
