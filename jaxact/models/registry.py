"""The models jaxact trains and runs: ``model_type`` -> model module, and what works on any of them.

Every model module provides the same interface (:class:`ModelModule`)::

    MODEL_TYPE, Config                                              # "act", ACTConfig
    variables = init(rng, config, *, backbone=None)                 # {"params", "constants"?}
    stats = dataset_norm_stats(dataset_stats, config)               # what the model normalises with
    loss, metrics = loss(variables, batch, rng, train, *, config)   # metrics hold "mae" in eval mode
    chunk = chunk(variables, obs, *, config)                        # (B, T, A) raw units
    execution(config) -> Execution                                  # how its chunks run by default
    camera_sizes(config) -> {camera key: (h, w)}                    # the sizes to render at ({}: any)
    config_for_dataset(base, overrides, *, camera_shapes, backbone_weights) -> Config
    resolve_kernels(config, *, compute_dtype, devices, strict) -> Config   # "auto" kernels -> concrete ones

``Config`` is a frozen dataclass with ``image_keys``, ``state_dim``, ``action_dim``, ``chunk_size`` and
``kernels`` (:class:`jaxact.models.kernels.KernelConfig`); a ``pretrained_backbone`` field, where a config has
one, names a local torchvision file :func:`init_variables` reads.

``variables`` carry the normalisation statistics under ``"norm_stats"``
(:func:`jaxact.models.normalize.with_norm_stats`). A new model is one file with these names plus one line in
:data:`MODELS` (its model type, its module and its default training preset). Everything here is model-agnostic::

    variables = init_variables("act", config, seed=0, backbone_weights="resnet18-f37072fd.pth")
    policy = build_policy("act", config, variables, norm_stats)      # a jaxact.models.policy.Policy
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable, Mapping
from types import ModuleType
from typing import Any, Protocol

import jax

from jaxact.models import act, bc, small_cnn
from jaxact.models.normalize import host_stats, with_norm_stats
from jaxact.models.policy import Execution, Policy, PolicyError, PolicySpec, dataclass_from_dict

__all__ = ["ModelModule", "ModelEntry", "MODELS", "model_types", "model_module", "train_preset", "config_from_dict", "camera_sizes",
           "policy_spec", "ModelChunk", "init_variables", "build_policy"]


class ModelModule(Protocol):
    """What a model module provides (see the module docstring); ``jaxact.models.act`` and ``bc`` are two."""

    MODEL_TYPE: str
    Config: type

    def init(self, rng: jax.Array, config: Any, *, backbone: Mapping[str, Any] | None = None) -> dict: ...

    def dataset_norm_stats(self, dataset_stats: Mapping[str, Mapping[str, Any]], config: Any) -> dict: ...

    def loss(self, variables: Any, batch: Mapping[str, Any], rng: jax.Array, train: bool = True, *,
             config: Any) -> tuple[jax.Array, dict]: ...

    def chunk(self, variables: Any, obs: Mapping[str, Any], *, config: Any) -> jax.Array: ...

    def execution(self, config: Any) -> Execution: ...

    def camera_sizes(self, config: Any) -> dict[str, tuple[int, int]]: ...

    def config_for_dataset(self, base: Mapping[str, Any], overrides: Mapping[str, Any], *,
                           camera_shapes: Mapping[str, tuple[int, int]], backbone_weights: Any = None) -> Any: ...

    def resolve_kernels(self, config: Any, *, compute_dtype: str | None = None, devices: Any = None,
                        strict: bool = True) -> Any: ...


@dataclasses.dataclass(frozen=True)
class ModelEntry:
    """A registered model: its module and the ``TrainConfig`` preset it trains with by default."""

    module: ModuleType
    train_preset: str  # a TrainConfig classmethod, e.g. "act_study"


MODELS: dict[str, ModelEntry] = {
    act.MODEL_TYPE: ModelEntry(act, "act_study"),
    bc.MODEL_TYPE: ModelEntry(bc, "bc_study"),
    small_cnn.MODEL_TYPE: ModelEntry(small_cnn, "small_cnn_cpu"),
}


def model_types() -> tuple[str, ...]:
    return tuple(MODELS)


def _entry(model_type: str, source: str) -> ModelEntry:
    if model_type not in MODELS:
        raise PolicyError(f"{source}: model_type {model_type!r} is unknown; expected one of {sorted(MODELS)}")
    return MODELS[model_type]


def model_module(model_type: str, source: str = "model_type") -> ModuleType:
    """The module of ``model_type`` (a ``PolicyError`` names the known types otherwise)."""
    return _entry(model_type, source).module


def train_preset(model_type: str) -> Callable[..., Any]:
    """The ``TrainConfig`` preset (a classmethod taking overrides) ``model_type`` trains with by default."""
    from jaxact.models.train import TrainConfig

    return getattr(TrainConfig, _entry(model_type, "model_type").train_preset)


def config_from_dict(model_type: str, data: Mapping[str, Any], source: str = "model_config"):
    """The model config of ``model_type`` from its JSON dict (as ``policy.json`` and ``config.json`` hold it)."""
    return dataclass_from_dict(model_module(model_type, source).Config, data, source=source)


def camera_sizes(model_type: str, config) -> dict[str, tuple[int, int]]:
    """{camera key: (height, width)} to render a policy's cameras at: those it was trained at (empty: any size)."""
    return dict(model_module(model_type).camera_sizes(config))


def policy_spec(config) -> PolicySpec:
    """What a model's policy reads and writes: its cameras, state and action widths and chunk length."""
    return PolicySpec(image_keys=config.image_keys, state_dim=config.state_dim, action_dim=config.action_dim,
                      chunk_size=config.chunk_size)


@dataclasses.dataclass(frozen=True)
class ModelChunk:
    """``(variables, obs) -> (B, T, A)``: a registered model's chunk function for one config. Equal (and equally
    hashed) for equal model types and configs, so compiled programs keyed on it are shared."""

    model_type: str
    config: Any

    def __call__(self, variables, obs) -> jax.Array:
        return model_module(self.model_type).chunk(variables, obs, config=self.config)


def init_variables(model_type: str, config, seed: int, backbone_weights: str | os.PathLike | None = None) -> dict:
    """Fresh variables ``{"params", "constants"?}`` of a model from ``jax.random.key(seed)``; the ResNet-18
    backbone from the local torchvision file ``backbone_weights`` (or, for a config naming one, its
    ``pretrained_backbone`` file) if given. Nothing is downloaded."""
    module = model_module(model_type)
    path = backbone_weights if backbone_weights is not None else getattr(config, "pretrained_backbone", None)
    backbone = None
    if path is not None:
        from jaxact.models.torchvision_io import load_torchvision_resnet18

        backbone = load_torchvision_resnet18(path)
    return module.init(jax.random.key(seed), config, backbone=backbone)


def build_policy(model_type: str, config, variables: Mapping[str, Any], norm_stats: Mapping[str, Mapping[str, Any]],
                 execution: Execution | None = None, *, control_hz: float | None = None) -> Policy:
    """A ``Policy`` of a model: ``variables`` (``{"params", "constants"?}``; any ``"norm_stats"`` in them is
    replaced by ``norm_stats``' mean/std), the statistics it normalises with (all of them are kept for saving) and
    its execution mode (default: the model's), the rate it was trained at (``control_hz``, the dataset's fps;
    None: unknown). The config's "auto" kernels are resolved for this process's first
    device; a saved choice this backend cannot run falls back to XLA with a warning."""
    module = model_module(model_type)
    config = module.resolve_kernels(config, strict=False)
    return Policy(ModelChunk(model_type, config), with_norm_stats(variables, norm_stats), policy_spec(config),
                  execution if execution is not None else module.execution(config), model_type=model_type,
                  model_config=config, norm_stats=host_stats(norm_stats), control_hz=control_hz)
