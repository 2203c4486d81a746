"""Dataset folder -> trained, saved policy, and any saved policy -> ``Policy``: the glue the CLI and examples share.

```python
trained = train_policy("datasets/sim_pick_place", "runs/act", model_type="act",
                       model_overrides={"chunk_size": 20, "dim_model": 128},
                       train_config=TrainConfig.act_study(steps=2000))
trained.policy                       # jaxact.models.policy.Policy of the best checkpoint (by val MAE)
trained.policy_dir                   # runs/act/policy: policy.json, params.msgpack, norm_stats.json
policy = load_policy("runs/act")     # a run folder, a saved policy folder or a LeRobot pretrained_model folder
```

``train_policy`` opens the dataset, splits it by episode (seeded), streams action-chunk batches of the training
episodes through ``jaxact.data.Loader`` (normalisation statistics from the training episodes only), builds the
model config from the dataset's features (state / action widths, camera keys and sizes) plus the overrides,
trains with ``jaxact.models.train.fit`` (checkpoints, ``metrics.jsonl``, ``loss.png`` under ``run_dir``) and saves
the best checkpoint's policy to ``run_dir/policy``.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxact.features import ACTION, OBS_STATE
from jaxact.models.policy import Execution, Policy, PolicyError, dataclass_from_dict

__all__ = ["MODEL_TYPES", "POLICY_DIR", "TrainedPolicy", "model_config_for", "init_variables",
           "build_policy", "train_policy", "load_policy", "policy_from_checkpoint"]

MODEL_TYPES = ("act", "bc")
POLICY_DIR = "policy"  # the exported policy inside a run folder


def _model_module(model_type: str):
    if model_type == "act":
        from jaxact.models import act

        return act
    if model_type == "bc":
        from jaxact.models import bc

        return bc
    raise PolicyError(f"model_type {model_type!r} is unknown; expected one of {MODEL_TYPES}")


def _config_class(model_type: str):
    module = _model_module(model_type)
    return module.ACTConfig if model_type == "act" else module.BCConfig


# ----------------------------------------------------------------------------------------- model configs
def _camera_shape(ds, key: str) -> tuple[int, int]:
    shape = ds.features[key].get("shape")
    if not shape or len(shape) != 3:
        raise PolicyError(f"{ds.root}/meta/info.json: feature {key!r} has shape {shape!r}; expected [H, W, 3]")
    return int(shape[0]), int(shape[1])


def model_config_for(ds, model_type: str, overrides: Mapping[str, Any] | None = None,
                     image_size: tuple[int, int] | None = None):
    """The model config for a dataset: its state / action widths and cameras, then ``overrides`` (config fields).

    ACT: ``image_shapes`` are the training image sizes (``image_size`` or each camera's native size) and
    ``n_action_steps`` follows ``chunk_size`` unless given. BC: ``image_size`` is left to the overrides (BC resizes
    inside the model).
    """
    overrides = dict(overrides or {})
    for key in (OBS_STATE, ACTION):
        if key not in ds.features:
            raise PolicyError(f"{ds.root}/meta/info.json: no {key!r} feature; a policy needs state and action")
    state_dim = int(np.prod(ds.features[OBS_STATE]["shape"]))
    action_dim = int(np.prod(ds.features[ACTION]["shape"]))
    cls = _config_class(model_type)
    fields = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise PolicyError(f"{model_type} config: unknown field(s) {unknown}; expected some of {sorted(fields)}")
    base: dict[str, Any] = {"state_dim": state_dim, "action_dim": action_dim}
    image_keys = tuple(overrides.pop("image_keys", ds.camera_keys))
    missing = [key for key in image_keys if key not in ds.camera_keys]
    if missing:
        raise PolicyError(f"{ds.root}: camera(s) {missing} not in the dataset; it has {list(ds.camera_keys)}")
    base["image_keys"] = image_keys
    if model_type == "act":
        base["image_shapes"] = tuple(tuple(image_size) if image_size else _camera_shape(ds, key) for key in image_keys)
        base["pretrained_backbone_weights"] = None
        chunk_size = int(overrides.get("chunk_size", cls.__dataclass_fields__["chunk_size"].default))
        if "n_action_steps" not in overrides and "temporal_ensemble_coeff" not in overrides:
            base["n_action_steps"] = chunk_size
    base.update(overrides)
    return cls(**base)


def init_variables(model_type: str, config, seed: int, backbone_weights: str | os.PathLike | None = None,
                   image_size: tuple[int, int] = (64, 64)) -> dict:
    """Fresh variables ``{"params", "constants"}`` of a model.

    ACT: the ResNet-18 from a local torchvision file ``backbone_weights`` if given. BC reads its own
    ``config.pretrained_backbone`` (``backbone_weights`` must then be None).
    """
    module = _model_module(model_type)
    if model_type == "act":
        params, constants = module.init_act(jax.random.key(seed), config, backbone_weights=backbone_weights,
                                            image_size=image_size)
        return {"params": params, "constants": constants}
    if backbone_weights is not None:
        raise PolicyError("init_variables: BC takes its backbone file from BCConfig.pretrained_backbone")
    return module.bc_init(jax.random.key(seed), config)


def build_policy(model_type: str, config, variables: Mapping[str, Any], norm_stats, execution: Execution | None = None
                 ) -> Policy:
    """A ``Policy`` from trained variables ``{"params", "constants"}`` and the training statistics."""
    module = _model_module(model_type)
    if model_type == "act":
        return module.make_act_policy(config, variables["params"], variables.get("constants", {}), norm_stats,
                                      execution)
    return module.make_bc_policy(config, dict(variables), norm_stats, execution)


# ------------------------------------------------------------------------------------------------ training
@dataclasses.dataclass
class TrainedPolicy:
    """What ``train_policy`` produced: the best checkpoint's policy, its folder, the fit result and the split."""

    policy: Policy
    policy_dir: Path
    run_dir: Path
    fit: Any  # jaxact.models.train.FitResult
    split: dict[str, np.ndarray]
    model_type: str
    model_config: Any
    norm_stats: dict

    def summary(self) -> dict[str, Any]:
        """JSON-ready report of the run: folders, steps, early stopping, best step and val MAE, the split."""
        return {"run_dir": str(self.run_dir), "policy": str(self.policy_dir), "steps": self.fit.step,
                "stopped_early": self.fit.stopped_early, "best_step": self.fit.best_step,
                "best_val_mae": self.fit.best_val_mae, "metrics": str(self.run_dir / "metrics.jsonl"),
                "split": {name: episodes.tolist() for name, episodes in self.split.items()}}


def train_policy(dataset: str | os.PathLike, run_dir: str | os.PathLike, *, model_type: str = "act",
                 model_overrides: Mapping[str, Any] | None = None, train_config=None,
                 split: Sequence[float] = (0.8, 0.2, 0.0), split_seed: int = 0,
                 image_size: tuple[int, int] | None = None, backbone_weights: str | os.PathLike | None = None,
                 cache_dir: str | None = None, resume: bool | int = False, progress: bool = True,
                 should_stop=None) -> TrainedPolicy:
    """Train an ACT or BC policy on a LeRobotDataset folder; save the best checkpoint's policy to ``run_dir/policy``.

    model_overrides: fields of ``ACTConfig`` / ``BCConfig`` (the dataset fills state/action widths and cameras).
    train_config: a ``TrainConfig`` (default ``TrainConfig.act_study()`` / ``TrainConfig.bc_study()``).
    split: (train, val, test) fractions or counts of whole episodes (``split_episodes``, seeded by ``split_seed``,
    which also seeds the sample order); validation runs on the val episodes when there are any. image_size:
    (height, width) the loader resizes frames to (None: native). backbone_weights: a local torchvision
    ResNet-18 file (nothing is downloaded). cache_dir: memory-map the decoded frames there instead of RAM.
    resume: ``fit``'s (True: the newest intact checkpoint of ``run_dir``; an int N: step N).
    should_stop: ``fit``'s ``should_stop(step) -> bool`` (a time budget; resume continues the run).
    """
    from jaxact.models.train import TrainConfig, act_loss_fn, dataset_loaders, fit

    if model_type not in MODEL_TYPES:
        raise PolicyError(f"model_type {model_type!r} is unknown; expected one of {MODEL_TYPES}")
    run_dir = Path(run_dir)
    if train_config is None:
        train_config = TrainConfig.act_study() if model_type == "act" else TrainConfig.bc_study()
    model_overrides = dict(model_overrides or {})
    if model_type == "bc" and backbone_weights is not None:
        model_overrides["pretrained_backbone"] = str(backbone_weights)
        backbone_weights = None
    if model_type == "act" and backbone_weights is not None:
        model_overrides.setdefault("pretrained_backbone_weights", "ResNet18_Weights.IMAGENET1K_V1")
    from jaxact.data import open_dataset

    config = model_config_for(open_dataset(dataset), model_type, model_overrides, image_size)
    ds, episodes, train_loader, val_loader = dataset_loaders(
        dataset, batch_size=train_config.batch_size, action_horizon=config.chunk_size, image_size=image_size,
        split=tuple(split), seed=split_seed, cache_dir=cache_dir)
    try:
        if model_type == "act":
            from jaxact.models.act import act_norm_stats

            norm_stats = act_norm_stats(train_loader.norm_stats, config)
            loss_fn = act_loss_fn(config, norm_stats)
        else:
            from jaxact.models.bc import bc_loss_fn

            norm_stats = {key: dict(value) for key, value in train_loader.norm_stats.items()}
            loss_fn = bc_loss_fn(config, norm_stats)
        init_size = image_size or (config.image_shapes[0] if model_type == "act" else config.image_size)
        variables = init_variables(model_type, config, train_config.seed, backbone_weights, tuple(init_size))
        result = fit(train_config, loss_fn, variables, train_loader, run_dir=run_dir, val_data=val_loader,
                     norm_stats=norm_stats, model_type=model_type, model_config=config, resume=resume,
                     progress=progress, should_stop=should_stop)
    finally:
        train_loader.close()
        if val_loader is not None:
            val_loader.close()
    best = result.best_variables()
    result.checkpointer.close()
    policy = build_policy(model_type, config, best, norm_stats)
    policy_dir = _save_policy(policy, run_dir / POLICY_DIR)
    (run_dir / "split.json").write_text(json.dumps({k: v.tolist() for k, v in episodes.items()}, indent=2) + "\n")
    return TrainedPolicy(policy=policy, policy_dir=policy_dir, run_dir=run_dir, fit=result, split=episodes,
                         model_type=model_type, model_config=config, norm_stats=norm_stats)


def _save_policy(policy: Policy, directory: Path) -> Path:
    """Save beside the run; a policy left by an earlier (resumed) run of the same folder is replaced only after
    the new one is fully written."""
    staging = directory.with_name(directory.name + ".tmp")
    if staging.exists():
        shutil.rmtree(staging)
    policy.save(staging)
    if directory.exists():
        previous = directory.with_name(directory.name + ".previous")
        if previous.exists():
            shutil.rmtree(previous)
        os.replace(directory, previous)
        os.replace(staging, directory)
        shutil.rmtree(previous)
    else:
        os.replace(staging, directory)
    return directory


# ------------------------------------------------------------------------------------------------- loading
def policy_from_checkpoint(run_dir: str | os.PathLike, step: int | None = None,
                           execution: Execution | None = None) -> Policy:
    """The policy of a training run's checkpoint (default: the best by val MAE, else the latest).

    Reads ``run_dir/config.json`` (model type and config, training config) and ``run_dir/norm_stats.json`` as
    ``fit`` writes them, and restores the parameters with ``jaxact.models.checkpoint.Checkpointer``.
    """
    from jaxact.data.stats import load_norm_stats
    from jaxact.models.checkpoint import Checkpointer
    from jaxact.models.train import CHECKPOINT_DIR, TrainConfig, create_train_state, make_optimizer

    run_dir = Path(run_dir)
    config_path = run_dir / "config.json"
    for path in (config_path, run_dir / "norm_stats.json", run_dir / CHECKPOINT_DIR):
        if not path.exists():
            raise PolicyError(f"{path}: missing; a training run folder holds config.json, norm_stats.json and "
                              f"{CHECKPOINT_DIR}/ (as jaxact.models.train.fit writes them)")
    try:
        run_config = json.loads(config_path.read_text())
    except json.JSONDecodeError as err:
        raise PolicyError(f"{config_path}: not valid JSON ({err})") from err
    model_type = run_config.get("model_type")
    if model_type not in MODEL_TYPES:
        raise PolicyError(f"{config_path}: model_type {model_type!r}; expected one of {MODEL_TYPES}")
    config = dataclass_from_dict(_config_class(model_type), run_config.get("model_config") or {},
                                 source=f"{config_path} model_config")
    train_config = dataclass_from_dict(TrainConfig, run_config.get("train_config") or {},
                                       source=f"{config_path} train_config")
    norm_stats = load_norm_stats(run_dir / "norm_stats.json")
    if model_type == "bc":  # parameter shapes only: the backbone file is not needed
        config_for_init, init_size = dataclasses.replace(config, pretrained_backbone=None), config.image_size
    else:  # ACT's parameter shapes do not depend on the image size
        config_for_init, init_size = config, (config.image_shapes[0] if config.image_shapes else (64, 64))
    template_vars = jax.eval_shape(lambda: init_variables(model_type, config_for_init, 0, None, tuple(init_size)))
    template_vars = jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), template_vars)
    optimizer = make_optimizer(train_config)
    template = create_train_state(template_vars, optimizer, train_config.seed)
    checkpointer = Checkpointer(run_dir / CHECKPOINT_DIR, keep=train_config.keep_checkpoints,
                                keep_best=train_config.keep_best)
    try:
        chosen = step
        if chosen is None:
            best = checkpointer.best_step()
            chosen = best if best is not None else checkpointer.latest_step()
        state, _, _ = checkpointer.restore(template, step=chosen)
    finally:
        checkpointer.close()
    return build_policy(model_type, config, jax.device_get(state.variables()), norm_stats, execution)


def load_policy(path: str | os.PathLike, execution: Execution | None = None) -> Policy:
    """A ``Policy`` from any saved form:

    - a saved policy folder (``policy.json``, ``params.msgpack``, ``norm_stats.json``: ``Policy.save``);
    - a training run folder (``fit``'s ``run_dir``): its exported ``policy/`` if present, else its best checkpoint;
    - a LeRobot ACT ``pretrained_model/`` folder (``config.json`` with ``"type": "act"`` and ``model.safetensors``),
      or a folder holding one.
    """
    from jaxact.models.policy import POLICY_CONFIG_FILE

    path = Path(path)
    if not path.is_dir():
        raise PolicyError(f"{path}: not a folder; expected a saved policy, a training run or a LeRobot "
                          "pretrained_model folder")
    if (path / POLICY_CONFIG_FILE).is_file():
        return Policy.load(path, execution)
    if (path / POLICY_DIR / POLICY_CONFIG_FILE).is_file():
        return Policy.load(path / POLICY_DIR, execution)
    for candidate in (path, path / "pretrained_model"):
        if (candidate / "model.safetensors").is_file() and (candidate / "config.json").is_file():
            from jaxact.models.act import load_lerobot

            return load_lerobot(candidate, execution)
    if (path / "checkpoints").is_dir():
        return policy_from_checkpoint(path, execution=execution)
    raise PolicyError(f"{path}: holds no {POLICY_CONFIG_FILE}, {POLICY_DIR}/{POLICY_CONFIG_FILE}, LeRobot "
                      "model.safetensors + config.json, or checkpoints/; expected a saved policy, a training run "
                      "or a LeRobot pretrained_model folder")
