"""The one normaliser of every model: images to float, LeRobot's MEAN_STD, and the statistics in the variables.

Models normalise inside their pure functions with the statistics they carry in their variables, under the
``"norm_stats"`` collection (:data:`NORM_STATS`): ``{feature: {"mean": array, "std": array}}`` float32, a small
pytree passed explicitly like the parameters. Put a dataset's statistics there once::

    variables = with_norm_stats(act.init(rng, config), act.dataset_norm_stats(loader.norm_stats, config))

The full statistics (min, max, quantiles, counts) stay on the host beside the policy (``norm_stats.json``); only
mean and std travel with the variables.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxact.features import IMAGENET_MEAN, IMAGENET_STD

__all__ = ["NORM_EPS", "NORM_STATS", "NormStatsError", "unit_float_image", "normalize", "unnormalize",
           "imagenet_normalize", "device_stats", "host_stats", "with_norm_stats", "without_norm_stats",
           "params_dtype", "stats_of", "state_action_stats"]

# LeRobot's normaliser epsilon (MEAN_STD: (x - mean) / (std + eps)).
NORM_EPS = 1e-8
# The variables collection holding the statistics a model normalises with.
NORM_STATS = "norm_stats"
_MOMENTS = ("mean", "std")


class NormStatsError(ValueError):
    """Statistics missing from a model's variables, or of the wrong size."""


def unit_float_image(image: jax.Array) -> jax.Array:
    """(..., 3) image as float32 in [0, 1]: uint8 is divided by 255, a float image is taken as already in [0, 1]."""
    image = jnp.asarray(image)
    if image.dtype == jnp.uint8:
        return image.astype(jnp.float32) / 255.0
    return image.astype(jnp.float32)


def _moment(stats: Mapping[str, Any], name: str, channels_last: bool) -> jax.Array:
    value = jnp.asarray(stats[name], jnp.float32)
    return value.reshape(-1) if channels_last else value


def normalize(x: jax.Array, stats: Mapping[str, Any], channels_last: bool = False) -> jax.Array:
    """LeRobot's MEAN_STD: (x - mean) / (std + 1e-8), broadcast over the trailing feature axis. ``channels_last``
    flattens the statistics first (image statistics stored as (3, 1, 1) applied to (..., H, W, 3))."""
    mean = _moment(stats, "mean", channels_last)
    std = _moment(stats, "std", channels_last)
    return (x - mean) / (std + NORM_EPS)


def unnormalize(x: jax.Array, stats: Mapping[str, Any]) -> jax.Array:
    """LeRobot's inverse: x * std + mean (no epsilon)."""
    return x * _moment(stats, "std", False) + _moment(stats, "mean", False)


def imagenet_normalize(image: jax.Array) -> jax.Array:
    """(image - ImageNet mean) / ImageNet std over the trailing RGB axis, for float images in [0, 1]."""
    return (image - jnp.asarray(IMAGENET_MEAN, jnp.float32)) / jnp.asarray(IMAGENET_STD, jnp.float32)


def device_stats(norm_stats: Mapping[str, Mapping[str, Any]]) -> dict[str, dict[str, jax.Array]]:
    """Mean and std of every feature that has them, as float32 arrays: what a model's variables carry."""
    out = {}
    for key, stats in norm_stats.items():
        moments = {name: jnp.asarray(stats[name], jnp.float32) for name in _MOMENTS if name in stats}
        if moments:
            out[key] = moments
    return out


def host_stats(norm_stats: Mapping[str, Mapping[str, Any]]) -> dict[str, dict[str, np.ndarray]]:
    """Every statistic as a host numpy array (what ``norm_stats.json`` and LeRobot's processor files hold)."""
    return {key: {name: np.asarray(jax.device_get(value)) for name, value in stats.items()}
            for key, stats in norm_stats.items()}


def with_norm_stats(variables: Mapping[str, Any], norm_stats: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    """``variables`` with their ``"norm_stats"`` collection set to the mean/std of ``norm_stats``."""
    return {**variables, NORM_STATS: device_stats(norm_stats)}


def without_norm_stats(variables: Mapping[str, Any]) -> dict[str, Any]:
    """``variables`` less the ``"norm_stats"`` collection: what a linen module's ``apply`` reads."""
    return {name: value for name, value in variables.items() if name != NORM_STATS}


def params_dtype(variables: Mapping[str, Any]) -> Any:
    """The dtype a model computes in: its parameters' (float32, or bfloat16 when the train step casts them)."""
    return jax.tree_util.tree_leaves(variables["params"])[0].dtype


def stats_of(variables: Mapping[str, Any], key: str, model: str, width: int | None = None) -> Mapping[str, Any]:
    """The mean/std of ``key`` from a model's variables; a ``NormStatsError`` names what is missing.

    ``width``: the feature size the model expects (checked against the statistics' size, at trace time).
    """
    if NORM_STATS not in variables:
        raise NormStatsError(f"{model}: the variables hold no {NORM_STATS!r} collection (they have "
                             f"{sorted(variables)}); add the dataset's statistics with "
                             "jaxact.models.normalize.with_norm_stats(variables, norm_stats)")
    stats = variables[NORM_STATS].get(key, {})
    missing = [name for name in _MOMENTS if name not in stats]
    if missing:
        raise NormStatsError(f"{model}: norm stats for {key!r} need 'mean' and 'std'; missing {missing} (norm stats "
                             f"hold {sorted(variables[NORM_STATS])})")
    if width is not None:
        for name in _MOMENTS:
            if int(np.size(stats[name])) != width:
                raise NormStatsError(f"norm stats for {key!r} have shape {tuple(np.shape(stats[name]))} ({name}); "
                                     f"{model} expects ({width},)")
    return stats


def state_action_stats(dataset_stats: Mapping[str, Mapping[str, Any]], widths: Mapping[str, int], model: str,
                       error: type[Exception] = NormStatsError) -> dict[str, dict[str, np.ndarray]]:
    """The dataset statistics (float32) of the features ``widths`` names ({feature key: width}, e.g. the state and
    the action), each checked to hold ``mean`` and ``std`` of that width; ``error`` names ``model`` otherwise."""
    for key, width in widths.items():
        if key not in dataset_stats or "mean" not in dataset_stats[key] or "std" not in dataset_stats[key]:
            raise error(f"{model} needs norm stats 'mean' and 'std' for {key!r}; got features {sorted(dataset_stats)}")
        shape = np.shape(dataset_stats[key]["mean"])
        if shape != (width,):
            raise error(f"norm stats for {key!r} have shape {shape}; {model} expects ({width},)")
    return {key: {name: np.asarray(value, np.float32) for name, value in dataset_stats[key].items()}
            for key in widths}
