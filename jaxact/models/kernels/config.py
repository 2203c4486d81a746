"""Which kernels a model runs: a field of its config, resolved once outside ``jit``, saved with the run.

``KernelConfig`` (``ACTConfig.kernels``, ``BCConfig.kernels``) names each choice; ``"auto"`` is resolved by
:func:`resolve` from the devices, the mesh and the compute dtype, before anything is traced::

    kernels, reasons = resolve(KernelConfig(), compute_dtype="bfloat16", devices=mesh.devices.flat,
                               head_dim=64, num_heads=8, dropout=0.1)
    kernels.attention, reasons["attention"]           # "cudnn", "GPU, bfloat16, cuDNN runs this shape"

The pipeline resolves a model's config when it trains (the resolved config is what ``config.json``, the
checkpoints and the exported ``policy.json`` hold, so a resumed run and its policy run the kernels it trained
with) and when it builds a policy (a saved choice this backend cannot run falls back to XLA, with a warning).
Traced code reads only the resolved choice and static shape rules; an ``"auto"`` that reaches it unresolved runs
the XLA formulation.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
import warnings
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxact.models.kernels import attention as attention_kernels

__all__ = ["KernelConfig", "KernelConfigError", "resolve", "attention_kernel", "dropout_attention_kernel",
           "cudnn_attention_runs", "pallas_attention_matches"]

logger = logging.getLogger("jaxact.models.kernels")

ATTENTION = ("auto", "xla", "cudnn")
DROPOUT_ATTENTION = ("auto", "xla", "pallas")
DROPOUT = ("hashed", "flax")
STEM_CONV = ("space_to_depth", "direct")
STEM_POOL = ("fused", "separate")
# Shapes the resolution probes the fused kernels on (batch, sequence); the head count and size are the model's.
_CUDNN_PROBE = (2, 128)
_PALLAS_PROBE = (2, 256)


class KernelConfigError(ValueError):
    """A kernel choice that is unknown, or that this backend / mesh cannot run."""


@dataclasses.dataclass(frozen=True)
class KernelConfig:
    """The kernels a model runs (all of them compute the same function, float rounding aside).

    attention: attention without dropout on the probabilities (inference, evaluation, ``dropout=0``): "xla"
        (softmax(q k^T) v in XLA ops), "cudnn" (cuDNN's fused attention, for 16-bit compute on a GPU, batches of at
        least ``cudnn_min_batch``, head dims a multiple of 8 up to 128), or "auto" (cuDNN where it applies).
    dropout_attention: attention with dropout on the probabilities (training): "xla" (the hashed keep mask and a
        recomputing backward pass, :func:`jaxact.models.kernels.attention.attention`), "pallas" (the same function
        as fused Pallas kernels, for 16-bit compute on one GPU, at least ``pallas_min_queries`` queries, head dims a
        power of two in [16, 128]), or "auto" (Pallas where it applies and a step runs on one device: XLA cannot
        split a custom call over a mesh).
    dropout: the feed-forward and residual dropouts: "hashed" (the hashed keep mask recomputed in the backward
        pass, nothing stored) or "flax" (``flax.linen.Dropout``). The draws differ; the rate is the same.
    stem_conv: ResNet-18's 7x7/2 stem conv: "space_to_depth" (a 4x4/1 conv over a 2x2 space-to-depth view) or
        "direct".
    stem_pool: the stem's ReLU + 3x3/2 max-pool: "fused" (one op; the backward reads an int8 index only) or
        "separate" (ReLU, then the max-pool).
    cudnn_min_batch / pallas_min_queries: smaller batches / shorter query sequences keep the XLA path (batch-1
        inference and ~100-query attention measured faster there).
    """

    attention: str = "auto"
    dropout_attention: str = "auto"
    dropout: str = "hashed"
    stem_conv: str = "space_to_depth"
    stem_pool: str = "fused"
    cudnn_min_batch: int = 2
    pallas_min_queries: int = 256

    def __post_init__(self):
        for name, allowed in (("attention", ATTENTION), ("dropout_attention", DROPOUT_ATTENTION),
                              ("dropout", DROPOUT), ("stem_conv", STEM_CONV), ("stem_pool", STEM_POOL)):
            if getattr(self, name) not in allowed:
                raise KernelConfigError(f"KernelConfig.{name}={getattr(self, name)!r}: expected one of {allowed}")
        for name in ("cudnn_min_batch", "pallas_min_queries"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise KernelConfigError(f"KernelConfig.{name}={value!r}: expected an int >= 1")

    @classmethod
    def coerce(cls, value: Any, owner: str) -> "KernelConfig":
        """A ``KernelConfig`` from itself or its dict (JSON); ``owner`` names the config field in errors."""
        if isinstance(value, cls):
            return value
        if not isinstance(value, Mapping):
            raise KernelConfigError(f"{owner}.kernels: expected a KernelConfig or a dict of its fields, got "
                                    f"{type(value).__name__}")
        fields = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(value) - fields)
        if unknown:
            raise KernelConfigError(f"{owner}.kernels: unknown field(s) {unknown}; expected some of {sorted(fields)}")
        return cls(**value)

    @property
    def resolved(self) -> bool:
        return "auto" not in (self.attention, self.dropout_attention)


# ------------------------------------------------------------------------------------------- in the model
def _sixteen_bit(x) -> bool:
    return jnp.dtype(x.dtype) in (jnp.dtype(jnp.bfloat16), jnp.dtype(jnp.float16))


def attention_kernel(kernels: KernelConfig, q, k) -> str:
    """"cudnn" or "xla": the kernel for dropout-free attention of q (B, Q, H, D) against k (B, K, H, D). Static:
    the resolved choice and the shapes and dtype only."""
    head_dim = q.shape[-1]
    if (kernels.attention == "cudnn" and _sixteen_bit(q) and q.shape[0] >= kernels.cudnn_min_batch
            and head_dim % 8 == 0 and head_dim <= 128):
        return "cudnn"
    return "xla"


def dropout_attention_kernel(kernels: KernelConfig, q, k) -> str:
    """"pallas" or "xla": the kernel for attention with probability dropout (static, as :func:`attention_kernel`)."""
    head_dim = q.shape[-1]
    if (kernels.dropout_attention == "pallas" and _sixteen_bit(q) and q.shape[1] >= kernels.pallas_min_queries
            and 16 <= head_dim <= 128 and head_dim & (head_dim - 1) == 0):
        return "pallas"
    return "xla"


# ------------------------------------------------------------------------------------------------ probes
@functools.lru_cache(maxsize=None)
def cudnn_attention_runs(dtype_name: str, q_shape: tuple, k_shape: tuple, masked: bool,
                         implementation: str = "cudnn") -> tuple[bool, str]:
    """(runs, detail): compile and run ``jax.nn.dot_product_attention`` once on ones of these shapes. Some cuDNN /
    driver / card / shape combinations are refused at trace time, others only at compile time. Call outside
    ``jit``. ``implementation`` is there for the CPU test of this mechanism."""
    try:
        dtype = jnp.dtype(dtype_name)
        q, k = np.ones(q_shape, dtype), np.ones(k_shape, dtype)
        mask = np.ones((k_shape[0], 1, 1, k_shape[1]), bool) if masked else None
        out = jax.jit(lambda q, k: jax.nn.dot_product_attention(
            q, k, k, mask=mask, implementation=implementation))(q, k)
        if not np.isfinite(np.asarray(out, np.float32)).all():
            return False, "non-finite output"
        return True, "runs"
    except Exception as err:  # noqa: BLE001 - any refusal means: use the XLA path
        return False, f"{type(err).__name__}: {err}"[:300]


@functools.lru_cache(maxsize=None)
def pallas_attention_matches(dtype_name: str, q_shape: tuple, k_shape: tuple, masked: bool, rate: float,
                             interpret: bool = False) -> tuple[bool, str]:
    """(matches, detail): compile the fused attention's forward and backward once on random inputs of these shapes
    and compare output and gradients with the XLA :func:`attention` (same keep mask). A refusal by the compiler,
    or a mismatch beyond 16-bit rounding, is False. Call outside ``jit``; ``interpret`` is for the CPU test."""
    try:
        dtype = jnp.dtype(dtype_name)
        rng = np.random.default_rng(0)
        q = jnp.asarray(rng.normal(size=q_shape) / math.sqrt(q_shape[-1]), dtype)
        k, v = (jnp.asarray(rng.normal(size=k_shape), dtype) for _ in range(2))
        key_mask = jnp.asarray((rng.random(k_shape[:2]) > 0.2) | (np.arange(k_shape[1]) == 0)) if masked else None
        seed = jnp.array([12345, 678], jnp.uint32)
        cotangent = jnp.asarray(rng.normal(size=q_shape), jnp.float32)

        def loss_and_grads(fn):
            loss = lambda q, k, v: jnp.sum(fn(q, k, v, key_mask, seed, rate).astype(jnp.float32) * cotangent)
            return jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2)))(q, k, v)

        fused = loss_and_grads(functools.partial(attention_kernels.flash_attention, interpret=interpret))
        unfused = loss_and_grads(attention_kernels.attention)
        for a, b in zip(jax.tree.leaves(fused), jax.tree.leaves(unfused)):
            a, b = np.asarray(a, np.float32), np.asarray(b, np.float32)
            if not np.isfinite(a).all() or np.abs(a - b).max() > 0.05 * (np.abs(b).max() + 1e-6):
                return False, "mismatch with the XLA attention"
        return True, "matches"
    except Exception as err:  # noqa: BLE001 - any refusal means: use the XLA path
        return False, f"{type(err).__name__}: {err}"[:300]


# ------------------------------------------------------------------------------------------------ resolve
def resolve(kernels: KernelConfig, *, compute_dtype: str, devices: Sequence[Any] | None = None,
            head_dim: int = 64, num_heads: int = 8, dropout: float = 0.1, strict: bool = True,
            platform: str | None = None, probe: bool = True) -> tuple[KernelConfig, dict[str, str]]:
    """(the config with every "auto" replaced by a concrete kernel, {field: why}). Outside ``jit``.

    devices: where the traced program runs (a mesh's devices; default: the first local device); several mean a
    sharded step, which keeps the Pallas kernels off. compute_dtype: "float32" or "bfloat16"; the fused kernels
    are 16-bit only. head_dim / num_heads / dropout: the model's attention, for the probes (one small compile
    each, cached per process). strict: an explicit choice this backend or mesh cannot run raises
    ``KernelConfigError``; otherwise (a saved policy loaded elsewhere) it falls back to "xla" with a warning.
    platform / probe: for tests (a platform other than the devices', no probe compiles).
    """
    devices = list(devices) if devices is not None else jax.local_devices()[:1]
    platform = platform or devices[0].platform
    num_devices = len(devices)
    gpu = platform in ("gpu", "cuda", "rocm")
    sixteen_bit = jnp.dtype(compute_dtype) in (jnp.dtype(jnp.bfloat16), jnp.dtype(jnp.float16))
    dtype_name = jnp.dtype(compute_dtype).name
    reasons: dict[str, str] = {}
    changes: dict[str, str] = {}

    def refuse(field: str, value: str, why: str) -> None:
        message = f"KernelConfig.{field}={value!r} cannot run here: {why}"
        if strict:
            raise KernelConfigError(message + "; choose 'xla' or 'auto'")
        warnings.warn(message + "; running 'xla' instead", stacklevel=4)
        changes[field] = "xla"
        reasons[field] = f"saved {value!r}, {why}: xla"

    # attention (no dropout): cuDNN
    if kernels.attention == "cudnn" and not gpu:
        refuse("attention", "cudnn", f"the backend is {platform}, not a GPU")
    elif kernels.attention == "cudnn":
        reasons["attention"] = "chosen"
    elif kernels.attention == "auto":
        if not gpu or not sixteen_bit:
            changes["attention"], reasons["attention"] = "xla", f"{platform}, {dtype_name}: xla"
        else:
            ok, detail = True, "not probed"
            if probe:
                for masked in (False, True):
                    shape = (*_CUDNN_PROBE, num_heads, head_dim)
                    ok, detail = cudnn_attention_runs(dtype_name, shape, shape, masked)
                    if not ok:
                        break
            changes["attention"] = "cudnn" if ok else "xla"
            reasons["attention"] = f"GPU, {dtype_name}, cuDNN probe: {detail}"
    else:
        reasons["attention"] = "chosen"

    # attention with dropout on the probabilities: Pallas
    if kernels.dropout_attention == "pallas" and not gpu:
        refuse("dropout_attention", "pallas", f"the backend is {platform}, not a GPU")
    elif kernels.dropout_attention == "pallas" and num_devices > 1:
        refuse("dropout_attention", "pallas", f"XLA cannot split its custom calls over {num_devices} devices")
    elif kernels.dropout_attention == "pallas":
        reasons["dropout_attention"] = "chosen"
    elif kernels.dropout_attention == "auto":
        if not gpu or not sixteen_bit:
            changes["dropout_attention"] = "xla"
            reasons["dropout_attention"] = f"{platform}, {dtype_name}: xla"
        elif num_devices > 1:
            changes["dropout_attention"] = "xla"
            reasons["dropout_attention"] = f"a step over {num_devices} devices: xla (custom calls cannot be split)"
        else:
            ok, detail = True, "not probed"
            if probe:
                shape = (*_PALLAS_PROBE, num_heads, head_dim)
                ok, detail = pallas_attention_matches(dtype_name, shape, shape, False, float(dropout))
            changes["dropout_attention"] = "pallas" if ok else "xla"
            reasons["dropout_attention"] = f"one GPU, {dtype_name}, Pallas probe: {detail}"
    else:
        reasons["dropout_attention"] = "chosen"

    resolved = dataclasses.replace(kernels, **changes)
    logger.info("kernels: %s (%s)", {f.name: getattr(resolved, f.name) for f in dataclasses.fields(resolved)},
                reasons)
    return resolved, reasons
