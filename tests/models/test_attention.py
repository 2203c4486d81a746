"""jaxact.models.attention: the memory-light training attention equals plain softmax attention with the same
dropout mask, in value and gradient, and its mask drops each probability with the asked-for rate."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxact.models.attention import attention, dropout_keep_mask, reference_attention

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
