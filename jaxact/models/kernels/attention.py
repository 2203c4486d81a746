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

Which of these a model runs is its config's choice (:class:`jaxact.models.kernels.KernelConfig`), never decided
here: :func:`flash_attention` (Pallas) where ``dropout_attention="pallas"``, :func:`cudnn_attention` where
``attention="cudnn"``, the XLA formulations otherwise.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import lax
from jax.experimental import pallas as pl

__all__ = ["attention", "cudnn_attention", "dropout_keep_mask", "flash_attention", "hashed_dropout",
           "reference_attention", "MAX_MASK_ELEMENTS"]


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
    _check_indexable(size, "dropout_keep_mask")
    index = jnp.zeros(shape, jnp.uint32)
    stride = 1
    for axis in reversed(range(len(shape))):
        index = index + lax.broadcasted_iota(jnp.uint32, shape, axis) * jnp.uint32(stride)
        stride *= shape[axis]
    bits = _mix32(_mix32(index ^ seed[0]) ^ seed[1])
    return bits >= _keep_threshold(rate)


MAX_MASK_ELEMENTS = 2**32 - 1  # the keep mask hashes a uint32 flat index: more elements would wrap it


def _check_indexable(size: int, caller: str) -> None:
    if size > MAX_MASK_ELEMENTS:
        raise ValueError(f"{caller}: {size} elements to mask; the keep mask indexes at most 2**32 - 1")


def _keep_threshold(rate: float):
    """uint32 threshold: a hash at or above it keeps its element (probability 1 - rate, to 2**-32)."""
    return jnp.uint32(min(int(round(rate * 2**32)), 2**32 - 1))


def _scores(q, k, key_mask):
    """(B, H, Q, K) float32 scores of q (B, Q, H, D) (already scaled) against k (B, K, H, D)."""
    scores = jnp.einsum("bqhd,bkhd->bhqk", q, k, preferred_element_type=jnp.float32)
    if key_mask is not None:
        scores = jnp.where(key_mask[:, None, None, :], scores, -jnp.inf)
    return scores


def cudnn_attention(q, k, v, key_mask=None):
    """cuDNN's fused (flash) attention through ``jax.nn.dot_product_attention``: softmax statistics in float32, no
    dropout. Arguments as :func:`reference_attention` (q already scaled); GPU and 16-bit q only."""
    mask = None if key_mask is None else key_mask[:, None, None, :]
    return jax.nn.dot_product_attention(q, k, v, mask=mask, scale=1.0, implementation="cudnn")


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
    has_mask = key_mask is not None
    key_mask, seed = _dropout_arguments("attention", q, k, key_mask, seed, rate)
    return _attention(q, k, v, key_mask, seed, float(rate), has_mask)


def _dropout_arguments(caller: str, q, k, key_mask, seed, rate: float):
    """(key_mask (B, K) bool, all True when None; seed (2,) uint32, zeros when None), checked for ``caller``."""
    if rate > 0.0 and seed is None:
        raise ValueError(f"{caller}: dropout rate > 0 needs a seed (2 uint32 words)")
    if rate > 0.0:
        batch, query_len, heads, _ = q.shape
        _check_indexable(batch * heads * query_len * k.shape[1], caller)
    seed = jnp.zeros((2,), jnp.uint32) if seed is None else jnp.asarray(seed, jnp.uint32)
    return (jnp.ones(k.shape[:2], bool) if key_mask is None else key_mask), seed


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


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def hashed_dropout(x, seed, rate: float):
    """Inverted dropout of ``x`` (any shape, < 2**32 elements) with the hashed keep mask of
    :func:`dropout_keep_mask`: kept elements scaled by 1 / (1 - rate). The backward pass recomputes the mask from
    the two seed words (uint32 (2,)), so no mask is stored and no random tensor is drawn."""
    return _dropped(x, seed, rate)


def _hashed_dropout_fwd(x, seed, rate):
    return _dropped(x, seed, rate), seed


def _hashed_dropout_bwd(rate, seed, d_out):
    return _dropped(d_out, seed, rate), None


hashed_dropout.defvjp(_hashed_dropout_fwd, _hashed_dropout_bwd)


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


# ---------------------------------------------------------------------------------------------------------------
# Fused (flash) attention in Pallas: the same function as :func:`attention`, keep mask included, in three kernels.
#
# The forward kernel walks the keys in blocks with an online softmax: scores, probabilities and the dropout mask
# live in registers only. Dropout multiplies each probability after normalisation, so the running sum of the
# undropped exponentials still normalises and the kept ones feed the output. The backward pass is flash
# attention's: d_v and d_k from a kernel over key blocks, d_q from one over query blocks, each recomputing the
# probabilities from the saved log-sum-exp; row_dot = <d_out, out> per row (with dropout too, since out already
# holds the dropped probabilities). Sequences are padded to the block size; padded keys get a -1e30 bias, padded
# queries zero rows and zero cotangents, so they add nothing. Runs on GPU (Triton) and, for the tests, in Pallas's
# interpreter on any backend.

_MASKED = -1e30

def _keep(seed_ref, flat_base, rows, cols, key_len, rate):
    """Keep mask (block_q, block_k) for rows / cols of one (batch, head): the same hash as
    :func:`dropout_keep_mask` of the unpadded (B, H, Q, K) index."""
    index = flat_base + rows[:, None].astype(jnp.uint32) * jnp.uint32(key_len) + cols[None, :].astype(jnp.uint32)
    seed = seed_ref[...]  # (2,): each word picked by a masked sum (a vector load and a reduction, no scalar load)
    first = jnp.arange(2) == 0
    seed0 = jnp.sum(jnp.where(first, seed, jnp.uint32(0)))
    seed1 = jnp.sum(jnp.where(first, jnp.uint32(0), seed))
    bits = _mix32(_mix32(index ^ seed0) ^ seed1)
    return bits >= _keep_threshold(rate)


def _flat_base(query_len, key_len, num_heads):
    batch, head = pl.program_id(1), pl.program_id(2)
    return ((batch * num_heads + head).astype(jnp.uint32) * jnp.uint32(query_len) * jnp.uint32(key_len))


def _fwd_kernel(seed_ref, q_ref, k_ref, v_ref, bias_ref, out_ref, lse_ref, *, block_q, block_k, num_q_blocks,
                num_k_blocks, rate, query_len, key_len, num_heads):
    del num_q_blocks  # the grid's length
    q_block = pl.program_id(0)
    q = q_ref[pl.ds(q_block * block_q, block_q), :]
    rows = q_block * block_q + jnp.arange(block_q)
    flat_base = _flat_base(query_len, key_len, num_heads)

    def body(j, carry):
        acc, row_max, row_sum = carry
        keys = pl.ds(j * block_k, block_k)
        scores = jnp.dot(q, k_ref[keys, :].T, preferred_element_type=jnp.float32) + bias_ref[keys][None, :]
        new_max = jnp.maximum(row_max, jnp.max(scores, axis=1))
        correction = jnp.exp(row_max - new_max)
        probs = jnp.exp(scores - new_max[:, None])
        row_sum = correction * row_sum + jnp.sum(probs, axis=1)
        if rate > 0.0:
            probs = jnp.where(_keep(seed_ref, flat_base, rows, j * block_k + jnp.arange(block_k), key_len, rate),
                              probs, 0.0)
        v = v_ref[keys, :]
        acc = correction[:, None] * acc + jnp.dot(probs.astype(v.dtype), v, preferred_element_type=jnp.float32)
        return acc, new_max, row_sum

    init = (jnp.zeros(q.shape, jnp.float32), jnp.full((block_q,), _MASKED, jnp.float32),
            jnp.zeros((block_q,), jnp.float32))
    acc, row_max, row_sum = lax.fori_loop(0, num_k_blocks, body, init)
    out_ref[...] = (acc * (1.0 / ((1.0 - rate) * row_sum))[:, None]).astype(out_ref.dtype)
    lse_ref[...] = row_max + jnp.log(row_sum)


def _dkdv_kernel(seed_ref, q_ref, k_ref, v_ref, bias_ref, d_out_ref, lse_ref, row_dot_ref, d_k_ref, d_v_ref, *,
                 block_q, block_k, num_q_blocks, num_k_blocks, rate, query_len, key_len, num_heads):
    del num_k_blocks  # the grid's length
    k_block = pl.program_id(0)
    own = pl.ds(k_block * block_k, block_k)
    k, v, bias = k_ref[own, :], v_ref[own, :], bias_ref[own]
    cols = k_block * block_k + jnp.arange(block_k)
    flat_base = _flat_base(query_len, key_len, num_heads)
    scale = 1.0 / (1.0 - rate)

    def body(i, carry):
        d_k, d_v = carry
        queries = pl.ds(i * block_q, block_q)
        q, d_out = q_ref[queries, :], d_out_ref[queries, :]
        scores = jnp.dot(q, k.T, preferred_element_type=jnp.float32) + bias[None, :]
        probs = jnp.exp(scores - lse_ref[queries][:, None])
        d_dropped = jnp.dot(d_out, v.T, preferred_element_type=jnp.float32)
        if rate > 0.0:
            keep = _keep(seed_ref, flat_base, i * block_q + jnp.arange(block_q), cols, key_len, rate)
            dropped = jnp.where(keep, probs * scale, 0.0)
            d_probs = jnp.where(keep, d_dropped * scale, 0.0)
        else:
            dropped, d_probs = probs, d_dropped
        d_v = d_v + jnp.dot(dropped.astype(d_out.dtype).T, d_out, preferred_element_type=jnp.float32)
        d_scores = (probs * (d_probs - row_dot_ref[queries][:, None])).astype(q.dtype)
        d_k = d_k + jnp.dot(d_scores.T, q, preferred_element_type=jnp.float32)
        return d_k, d_v

    zeros = jnp.zeros(k.shape, jnp.float32)
    d_k, d_v = lax.fori_loop(0, num_q_blocks, body, (zeros, zeros))
    d_k_ref[...] = d_k.astype(d_k_ref.dtype)
    d_v_ref[...] = d_v.astype(d_v_ref.dtype)


def _dq_kernel(seed_ref, q_ref, k_ref, v_ref, bias_ref, d_out_ref, lse_ref, row_dot_ref, d_q_ref, *,
               block_q, block_k, num_q_blocks, num_k_blocks, rate, query_len, key_len, num_heads):
    del num_q_blocks  # the grid's length
    q_block = pl.program_id(0)
    own = pl.ds(q_block * block_q, block_q)
    q, d_out, lse, row_dot = q_ref[own, :], d_out_ref[own, :], lse_ref[own], row_dot_ref[own]
    rows = q_block * block_q + jnp.arange(block_q)
    flat_base = _flat_base(query_len, key_len, num_heads)
    scale = 1.0 / (1.0 - rate)

    def body(j, d_q):
        keys = pl.ds(j * block_k, block_k)
        k = k_ref[keys, :]
        scores = jnp.dot(q, k.T, preferred_element_type=jnp.float32) + bias_ref[keys][None, :]
        probs = jnp.exp(scores - lse[:, None])
        d_probs = jnp.dot(d_out, v_ref[keys, :].T, preferred_element_type=jnp.float32)
        if rate > 0.0:
            keep = _keep(seed_ref, flat_base, rows, j * block_k + jnp.arange(block_k), key_len, rate)
            d_probs = jnp.where(keep, d_probs * scale, 0.0)
        d_scores = (probs * (d_probs - row_dot[:, None])).astype(k.dtype)
        return d_q + jnp.dot(d_scores, k, preferred_element_type=jnp.float32)

    d_q = lax.fori_loop(0, num_k_blocks, body, jnp.zeros(q.shape, jnp.float32))
    d_q_ref[...] = d_q.astype(d_q_ref.dtype)


def _round_up(n, m):
    return -(-n // m) * m


def _compiler_params(num_warps, num_stages):
    from jax.experimental.pallas import triton as plgpu  # noqa: PLC0415 - the GPU backend, only when compiling
    params = getattr(plgpu, "CompilerParams", None) or getattr(plgpu, "TritonCompilerParams")
    return params(num_warps=num_warps, num_stages=num_stages)


def _fused_call(kernel, grid_len, out_shapes, out_block, args, *, static, launch, interpret, name):
    """pallas_call over the grid (grid_len, B, H) with q-like (B, L, H, D) inputs whole per (batch, head);
    ``launch`` = (num_warps, num_stages) for Triton."""
    seed, q, k, v, bias, *rest = args
    whole = lambda x: pl.BlockSpec((None, x.shape[1], None, x.shape[3]), lambda _, b, h: (b, 0, h, 0))
    per_row = lambda x: pl.BlockSpec((None, None, x.shape[2]), lambda _, b, h: (b, h, 0))
    in_specs = [pl.BlockSpec((2,), lambda *_: (0,)), whole(q), whole(k), whole(v),
                pl.BlockSpec((None, bias.shape[1]), lambda _, b, h: (b, 0))]
    in_specs += [whole(x) if x.ndim == 4 else per_row(x) for x in rest]
    return pl.pallas_call(
        functools.partial(kernel, **static), grid=(grid_len, q.shape[0], q.shape[2]), in_specs=in_specs,
        out_specs=out_block, out_shape=out_shapes, interpret=interpret, name=name,
        **({} if interpret else {"compiler_params": _compiler_params(*launch)}))(*args)


def flash_attention(q, k, v, key_mask=None, seed=None, rate: float = 0.0, *, block_q: int = 64,
                    block_k: int = 64, num_warps: int = 4, num_stages: int = 2, interpret: bool = False):
    """:func:`attention` (same arguments, same keep mask, same result up to float rounding) as fused Pallas
    kernels: memory O(B H L) instead of O(B H Q K). ``interpret`` runs the kernels in Pallas's interpreter (tests
    on CPU). Block sizes are powers of two >= 16; sequences are padded to them. ``num_warps`` / ``num_stages``:
    Triton's launch parameters for all three kernels."""
    key_mask, seed = _dropout_arguments("flash_attention", q, k, key_mask, seed, rate)
    return _flash(q, k, v, key_mask, seed, float(rate), int(block_q), int(block_k),
                  (int(num_warps), int(num_stages)), bool(interpret))


def _flash_layout(q, k, key_mask, rate, block_q, block_k):
    """Padded lengths, the (B, K_pad) float32 key bias and the kernels' static parameters."""
    query_len, key_len = q.shape[1], k.shape[1]
    q_pad, k_pad = _round_up(query_len, block_q), _round_up(key_len, block_k)
    bias = jnp.pad(jnp.where(key_mask, 0.0, _MASKED).astype(jnp.float32), ((0, 0), (0, k_pad - key_len)),
                   constant_values=_MASKED)
    static = dict(rate=rate, block_q=block_q, block_k=block_k, num_q_blocks=q_pad // block_q,
                  num_k_blocks=k_pad // block_k, query_len=query_len, key_len=key_len, num_heads=q.shape[2])
    return q_pad, k_pad, bias, static


def _pad_length(x, length):
    """(B, L, H, D) zero-padded along L to ``length``."""
    return jnp.pad(x, ((0, 0), (0, length - x.shape[1]), (0, 0), (0, 0)))


@functools.partial(jax.custom_vjp, nondiff_argnums=(5, 6, 7, 8, 9))
def _flash(q, k, v, key_mask, seed, rate, block_q, block_k, launch, interpret):
    return _flash_fwd(q, k, v, key_mask, seed, rate, block_q, block_k, launch, interpret)[0]


def _flash_fwd(q, k, v, key_mask, seed, rate, block_q, block_k, launch, interpret):
    q_pad, k_pad, bias, static = _flash_layout(q, k, key_mask, rate, block_q, block_k)
    batch, _, heads, dim = q.shape
    padded = (seed, _pad_length(q, q_pad), _pad_length(k, k_pad), _pad_length(v, k_pad), bias)
    out_block = [pl.BlockSpec((None, block_q, None, dim), lambda i, b, h: (b, i, h, 0)),
                 pl.BlockSpec((None, None, block_q), lambda i, b, h: (b, h, i))]
    out_shapes = [jax.ShapeDtypeStruct(padded[1].shape, q.dtype),
                  jax.ShapeDtypeStruct((batch, heads, q_pad), jnp.float32)]
    out, lse = _fused_call(_fwd_kernel, static["num_q_blocks"], out_shapes, out_block, padded, static=static,
                           launch=launch, interpret=interpret, name="jaxact_flash_fwd")
    out = out[:, :q.shape[1]]
    return out, (q, k, v, key_mask, seed, out, lse)


def _flash_bwd(rate, block_q, block_k, launch, interpret, residuals, d_out):
    q, k, v, key_mask, seed, out, lse = residuals
    q_pad, k_pad, bias, static = _flash_layout(q, k, key_mask, rate, block_q, block_k)
    dim = q.shape[3]
    row_dot = jnp.einsum("bqhd,bqhd->bhq", d_out.astype(jnp.float32), out.astype(jnp.float32))
    row_dot = jnp.pad(row_dot, ((0, 0), (0, 0), (0, q_pad - q.shape[1])))
    args = (seed, _pad_length(q, q_pad), _pad_length(k, k_pad), _pad_length(v, k_pad), bias,
            _pad_length(d_out.astype(q.dtype), q_pad), lse, row_dot)
    kv_block = pl.BlockSpec((None, block_k, None, dim), lambda j, b, h: (b, j, h, 0))
    kv_shape = jax.ShapeDtypeStruct(args[2].shape, k.dtype)
    d_k, d_v = _fused_call(_dkdv_kernel, static["num_k_blocks"], [kv_shape, kv_shape], [kv_block, kv_block], args,
                           static=static, launch=launch, interpret=interpret, name="jaxact_flash_dkdv")
    d_q = _fused_call(_dq_kernel, static["num_q_blocks"], jax.ShapeDtypeStruct(args[1].shape, q.dtype),
                      pl.BlockSpec((None, block_q, None, dim), lambda i, b, h: (b, i, h, 0)), args,
                      static=static, launch=launch, interpret=interpret, name="jaxact_flash_dq")
    return d_q[:, :q.shape[1]], d_k[:, :k.shape[1]], d_v[:, :k.shape[1]], None, None


_flash.defvjp(_flash_fwd, _flash_bwd)
