"""jaxact.models.kernels.attention: the memory-light training attention equals plain softmax attention with the same
dropout mask, in value and gradient, and its mask drops each probability with the asked-for rate."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxact.models.kernels.attention import (attention, dropout_keep_mask, flash_attention, hashed_dropout,
                                             reference_attention)

B, Q, K, H, D = 2, 5, 7, 3, 4


def _inputs(seed=0, dtype=jnp.float32):
    rng = np.random.default_rng(seed)
    q, k, v = (jnp.asarray(rng.normal(size=shape), dtype) for shape in [(B, Q, H, D), (B, K, H, D), (B, K, H, D)])
    key_mask = jnp.asarray(rng.random((B, K)) > 0.4).at[:, 0].set(True)
    return q, k, v, key_mask


@pytest.mark.parametrize("rate", [0.0, 0.1, 0.5])
@pytest.mark.parametrize("masked", [False, True])
def test_value_and_gradients_equal_plain_attention_with_the_same_mask(rate, masked):
    q, k, v, key_mask = _inputs()
    key_mask = key_mask if masked else None
    seed = jnp.array([123, 456], jnp.uint32)
    keep = dropout_keep_mask(seed, (B, H, Q, K), rate) if rate else None

    def fused(q, k, v):
        return jnp.sum(jnp.sin(attention(q, k, v, key_mask, seed, rate)))

    def plain(q, k, v):
        return jnp.sum(jnp.sin(reference_attention(q, k, v, key_mask, keep, rate)))

    np.testing.assert_allclose(fused(q, k, v), plain(q, k, v), rtol=1e-5)
    for got, want in zip(jax.grad(fused, (0, 1, 2))(q, k, v), jax.grad(plain, (0, 1, 2))(q, k, v)):
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-6)


def test_masked_keys_get_no_weight_and_no_gradient():
    q, k, v, key_mask = _inputs()
    seed = jnp.array([1, 2], jnp.uint32)
    out = attention(q, k, v, key_mask, seed, 0.1)
    changed_v = jnp.where(key_mask[:, :, None, None], v, 1e3)  # values behind masked keys do not matter
    np.testing.assert_array_equal(attention(q, k, changed_v, key_mask, seed, 0.1), out)
    d_k = jax.grad(lambda k: jnp.sum(attention(q, k, v, key_mask, seed, 0.1)))(k)
    np.testing.assert_array_equal(np.asarray(d_k)[~np.asarray(key_mask)], 0.0)


def test_bfloat16_inputs_follow_the_float32_result():
    q, k, v, key_mask = _inputs()
    seed = jnp.array([7, 8], jnp.uint32)
    want = attention(q, k, v, key_mask, seed, 0.1)
    got = attention(*(x.astype(jnp.bfloat16) for x in (q, k, v)), key_mask, seed, 0.1)
    assert got.dtype == jnp.bfloat16
    np.testing.assert_allclose(np.asarray(got, np.float32), want, atol=0.05)


def test_keep_mask_is_deterministic_and_drops_at_the_rate():
    seed = jnp.array([2026, 12], jnp.uint32)
    shape = (8, 8, 64, 602)
    keep = np.asarray(dropout_keep_mask(seed, shape, 0.1))
    np.testing.assert_array_equal(keep, dropout_keep_mask(seed, shape, 0.1))
    n = keep.size
    assert abs((1 - keep.mean()) - 0.1) < 5 * np.sqrt(0.1 * 0.9 / n)  # 5 sigma
    # Neighbours are independent: P(both dropped) = rate^2 along the key axis and along the batch axis.
    dropped = ~keep
    for a, b in [(dropped[..., 1:], dropped[..., :-1]), (dropped[1:], dropped[:-1])]:
        assert abs((a & b).mean() - 0.01) < 5 * np.sqrt(0.01 * 0.99 / a.size)
    other = np.asarray(dropout_keep_mask(jnp.array([2026, 13], jnp.uint32), shape, 0.1))
    assert abs((dropped & other).mean() - 0.09) < 5 * np.sqrt(0.09 * 0.91 / n)  # another seed: another mask
    assert np.asarray(dropout_keep_mask(seed, shape, 0.0)).all()


def test_dropout_needs_a_seed():
    q, k, v, _ = _inputs()
    with pytest.raises(ValueError, match="seed"):
        attention(q, k, v, None, None, 0.1)


# The fused Pallas kernels (flash_attention) run here in Pallas's interpreter; on a GPU they compile with Triton.
# Lengths that are not multiples of the blocks exercise the padding of queries and keys.
@pytest.mark.parametrize("rate", [0.0, 0.1])
@pytest.mark.parametrize("masked", [False, True])
def test_fused_attention_equals_the_unfused_one_in_value_and_gradient(rate, masked):
    rng = np.random.default_rng(3)
    q_len, k_len = 37, 21  # blocks of 16: 3 query blocks (11 padded rows), 2 key blocks (11 padded keys)
    q = jnp.asarray(rng.normal(size=(B, q_len, H, 16)) / 4, jnp.float32)
    k, v = (jnp.asarray(rng.normal(size=(B, k_len, H, 16)), jnp.float32) for _ in range(2))
    key_mask = jnp.asarray(rng.random((B, k_len)) > 0.4).at[:, 0].set(True) if masked else None
    seed = jnp.array([99, 7], jnp.uint32)
    weights = jnp.asarray(rng.normal(size=q.shape), jnp.float32)

    def loss(fn):
        return lambda q, k, v: jnp.sum(fn(q, k, v, key_mask, seed, rate) * weights)

    fused = loss(lambda *a: flash_attention(*a, block_q=16, block_k=16, interpret=True))
    unfused = loss(attention)
    np.testing.assert_allclose(fused(q, k, v), unfused(q, k, v), rtol=1e-5)
    for got, want in zip(jax.grad(fused, (0, 1, 2))(q, k, v), jax.grad(unfused, (0, 1, 2))(q, k, v)):
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5)


def test_fused_attention_in_bfloat16_follows_the_float32_result():
    q, k, v, key_mask = _inputs(dtype=jnp.float32)
    q, k, v = (jnp.pad(x, ((0, 0), (0, 0), (0, 0), (0, 16 - D))) for x in (q, k, v))  # head dim 16
    seed = jnp.array([7, 8], jnp.uint32)
    want = attention(q, k, v, key_mask, seed, 0.1)
    got = flash_attention(*(x.astype(jnp.bfloat16) for x in (q, k, v)), key_mask, seed, 0.1, block_q=16,
                          block_k=16, interpret=True)
    assert got.dtype == jnp.bfloat16 and got.shape == want.shape
    np.testing.assert_allclose(np.asarray(got, np.float32), want, atol=0.05)


def test_fused_attention_needs_a_seed_for_dropout():
    q, k, v, _ = _inputs()
    with pytest.raises(ValueError, match="seed"):
        flash_attention(q, k, v, None, None, 0.1, interpret=True)


def test_fused_attention_refuses_more_scores_than_the_keep_mask_can_index():
    q = jax.ShapeDtypeStruct((2**12, 2**10, 1, 16), jnp.bfloat16)  # 2**32 scores against as many keys
    with pytest.raises(ValueError, match="2\\*\\*32"):
        jax.eval_shape(lambda q: flash_attention(q, q, q, None, jnp.zeros(2, jnp.uint32), 0.1, interpret=True), q)


def test_hashed_dropout_scales_the_kept_elements_and_its_gradient_uses_the_same_mask():
    x = jnp.asarray(np.random.default_rng(3).normal(size=(4, 50, 64)), jnp.float32)
    seed = jnp.array([99, 7], jnp.uint32)
    keep = np.asarray(dropout_keep_mask(seed, x.shape, 0.25))
    out = hashed_dropout(x, seed, 0.25)
    np.testing.assert_allclose(out, np.where(keep, np.asarray(x) / 0.75, 0.0), rtol=1e-6)
    assert 0.72 < keep.mean() < 0.78
    cotangent = jnp.asarray(np.random.default_rng(4).normal(size=x.shape), jnp.float32)
    d_x = jax.grad(lambda x: jnp.sum(hashed_dropout(x, seed, 0.25) * cotangent))(x)
    np.testing.assert_allclose(d_x, np.where(keep, np.asarray(cotangent) / 0.75, 0.0), rtol=1e-6)
    assert not np.array_equal(np.asarray(hashed_dropout(x, jnp.array([99, 8], jnp.uint32), 0.25)), out)
    np.testing.assert_array_equal(hashed_dropout(x, seed, 0.0), x)
