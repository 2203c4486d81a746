"""LeRobot's optimizer preset in optax: torch's global-norm clip, then AdamW (or torch's Adam), with a separate
learning rate for the backbone; ``global_norm`` in a few reductions."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import optax

from jaxact.models.train.config import TrainConfig

__all__ = ["global_norm", "backbone_labels", "clip_by_global_norm_torch", "make_optimizer"]


_NORM_LEAVES_PER_REDUCTION = 32


def global_norm(tree) -> jax.Array:
    """The L2 norm over all leaves of ``tree`` (float32 scalar), as ``optax.global_norm``, in a few reductions.

    optax reduces every leaf on its own: on a GPU that is one small kernel per leaf (ACT has 193 parameter leaves,
    about 0.6 ms of a bf16 train step on an H200, measured). Here the leaves are raveled and concatenated in
    groups of 32, so XLA emits one fused reduction per group. (Reducing the large leaves alone instead, without
    copying them, was 0.16 ms slower a step on an H100.)
    """
    leaves = [jnp.ravel(leaf).astype(jnp.float32) for leaf in jax.tree_util.tree_leaves(tree)]
    if not leaves:
        return jnp.zeros((), jnp.float32)
    groups = [leaves[i:i + _NORM_LEAVES_PER_REDUCTION] for i in range(0, len(leaves), _NORM_LEAVES_PER_REDUCTION)]
    return jnp.sqrt(sum(jnp.sum(jnp.square(jnp.concatenate(group))) for group in groups))


def backbone_labels(params) -> Any:
    """'backbone' for leaves under a module whose name starts with 'backbone', else 'default' (same tree)."""

    def label(path, _):
        names = [getattr(entry, "key", getattr(entry, "name", "")) for entry in path]
        return "backbone" if any(str(n).startswith("backbone") for n in names) else "default"

    return jax.tree_util.tree_map_with_path(label, params)


def clip_by_global_norm_torch(max_norm: float, *, first_in_chain: bool = False) -> optax.GradientTransformationExtraArgs:
    """torch's ``clip_grad_norm_``: g * min(1, max_norm / (||g||_2 + 1e-6)) over all leaves.

    ``first_in_chain=True`` says this clip sees the raw gradients (it is the optimizer's first transformation, as
    in :func:`make_optimizer`): it then takes ||g||_2 from the ``global_grad_norm`` extra argument when given
    (the train step computes that norm once, for its ``grad_norm`` metric too). Otherwise, or without the
    argument, it computes the norm of the updates it receives.
    """

    def update_fn(updates, state, params=None, *, global_grad_norm=None, **extra_args):
        del params, extra_args
        given = first_in_chain and global_grad_norm is not None
        norm = global_grad_norm if given else global_norm(updates)
        scale = jnp.minimum(1.0, max_norm / (norm + 1e-6))
        return jax.tree_util.tree_map(lambda g: (g * scale).astype(g.dtype), updates), state

    return optax.GradientTransformationExtraArgs(lambda params: optax.EmptyState(), update_fn)


def _adam_like(config: TrainConfig, lr: float) -> optax.GradientTransformation:
    b1, b2 = config.betas
    if config.optimizer == "adamw":
        return optax.adamw(lr, b1=b1, b2=b2, eps=config.adam_eps, weight_decay=config.weight_decay)
    parts = [optax.add_decayed_weights(config.weight_decay)] if config.weight_decay else []
    return optax.chain(*parts, optax.adam(lr, b1=b1, b2=b2, eps=config.adam_eps))


def make_optimizer(config: TrainConfig) -> optax.GradientTransformation:
    """Global-norm clip, then (Adam|AdamW) with ``lr`` for most params and ``backbone_lr`` for the backbone."""
    parts = [clip_by_global_norm_torch(config.grad_clip_norm, first_in_chain=True)] if config.grad_clip_norm is not None else []
    if config.backbone_lr == config.lr:
        parts.append(_adam_like(config, config.lr))
    else:
        parts.append(
            optax.multi_transform(
                {"default": _adam_like(config, config.lr), "backbone": _adam_like(config, config.backbone_lr)},
                backbone_labels,
            )
        )
    return optax.chain(*parts)
