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
import functools
import json
import logging
import os
import shutil
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxact.features import ACTION, OBS_STATE
from jaxact.models import registry
from jaxact.models.normalize import with_norm_stats
from jaxact.models.policy import Execution, Policy, PolicyError, dataclass_from_dict
from jaxact.models.registry import build_policy, init_variables

__all__ = ["POLICY_DIR", "TrainedPolicy", "model_config_for", "init_variables", "build_policy", "train_policy",
           "load_policy", "policy_from_checkpoint"]

POLICY_DIR = "policy"  # the exported policy inside a run folder
logger = logging.getLogger("jaxact.models.pipeline")


# ----------------------------------------------------------------------------------------- model configs
def _camera_shape(ds, key: str) -> tuple[int, int]:
    shape = ds.features[key].get("shape")
    if not shape or len(shape) != 3:
        raise PolicyError(f"{ds.root}/meta/info.json: feature {key!r} has shape {shape!r}; expected [H, W, 3]")
    return int(shape[0]), int(shape[1])


def model_config_for(ds, model_type: str, overrides: Mapping[str, Any] | None = None,
                     image_size: tuple[int, int] | None = None, backbone_weights: str | os.PathLike | None = None):
    """The model config for a dataset: its state / action widths and cameras, then ``overrides`` (config fields).

    The model module fills in the rest from the training image sizes (``image_size`` or each camera's native size)
    and the backbone file (``config_for_dataset``: ACT's ``image_shapes`` and ``n_action_steps``, BC's
    ``pretrained_backbone``).
    """
    module = registry.model_module(model_type)
    overrides = dict(overrides or {})
    for key in (OBS_STATE, ACTION):
        if key not in ds.features:
            raise PolicyError(f"{ds.root}/meta/info.json: no {key!r} feature; a policy needs state and action")
    fields = {f.name for f in dataclasses.fields(module.Config)}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise PolicyError(f"{model_type} config: unknown field(s) {unknown}; expected some of {sorted(fields)}")
    image_keys = tuple(overrides.pop("image_keys", ds.camera_keys))
    missing = [key for key in image_keys if key not in ds.camera_keys]
    if missing:
        raise PolicyError(f"{ds.root}: camera(s) {missing} not in the dataset; it has {list(ds.camera_keys)}")
    base = {"state_dim": int(np.prod(ds.features[OBS_STATE]["shape"])),
            "action_dim": int(np.prod(ds.features[ACTION]["shape"])), "image_keys": image_keys}
    camera_shapes = {key: tuple(image_size) if image_size else _camera_shape(ds, key) for key in image_keys}
    return module.config_for_dataset(base, overrides, camera_shapes=camera_shapes, backbone_weights=backbone_weights)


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
                "kernels": dataclasses.asdict(self.model_config.kernels),
                "split": {name: episodes.tolist() for name, episodes in self.split.items()}}


def train_policy(dataset: str | os.PathLike, run_dir: str | os.PathLike, *, model_type: str = "act",
                 model_overrides: Mapping[str, Any] | None = None, train_config=None,
                 split: Sequence[float] = (0.8, 0.2, 0.0), split_seed: int = 0,
                 image_size: tuple[int, int] | None = None, backbone_weights: str | os.PathLike | None = None,
                 cache_dir: str | None = None, resume: bool | int = False, progress: bool = True,
                 should_stop=None) -> TrainedPolicy:
    """Train an ACT or BC policy on a LeRobotDataset folder; save the best checkpoint's policy to ``run_dir/policy``.

    model_type: a registered model (``jaxact.models.registry.MODELS``: "act", "bc").
    model_overrides: fields of its config (``ACTConfig`` / ``BCConfig``; the dataset fills state/action widths and
    cameras). train_config: a ``TrainConfig`` (default: the model's preset, ``TrainConfig.act_study()`` /
    ``TrainConfig.bc_study()``).
    split: (train, val, test) fractions or counts of whole episodes (``split_episodes``, seeded by ``split_seed``,
    which also seeds the sample order); validation runs on the val episodes when there are any. image_size:
    (height, width) the loader resizes frames to (None: native). backbone_weights: a local torchvision
    ResNet-18 file (nothing is downloaded). cache_dir: memory-map the decoded frames there instead of RAM.
    resume: ``fit``'s (True: the newest intact checkpoint of ``run_dir``; an int N: step N).
    should_stop: ``fit``'s ``should_stop(step) -> bool`` (a time budget; resume continues the run).
    """
    from jaxact.data import open_dataset
    from jaxact.models.train import dataset_loaders, fit, make_mesh

    module = registry.model_module(model_type)
    run_dir = Path(run_dir)
    if train_config is None:
        train_config = registry.train_preset(model_type)()
    source_dataset = open_dataset(dataset)
    control_hz = float(source_dataset.fps)  # the policy acts at the rate of the frames it learned from
    config = model_config_for(source_dataset, model_type, model_overrides, image_size, backbone_weights)
    config = _training_kernels(module, config, train_config, run_dir, resume, make_mesh(train_config.data_parallel))
    ds, episodes, train_loader, val_loader = dataset_loaders(
        dataset, batch_size=train_config.batch_size, action_horizon=config.chunk_size, image_size=image_size,
        split=tuple(split), seed=split_seed, cache_dir=cache_dir)
    try:
        norm_stats = module.dataset_norm_stats(train_loader.norm_stats, config)
        variables = with_norm_stats(init_variables(model_type, config, train_config.seed, backbone_weights),
                                    norm_stats)
        result = fit(train_config, functools.partial(module.loss, config=config), variables, train_loader,
                     run_dir=run_dir, val_data=val_loader, norm_stats=norm_stats, model_type=model_type,
                     model_config=config, resume=resume, control_hz=control_hz, progress=progress,
                     should_stop=should_stop)
    finally:
        train_loader.close()
        if val_loader is not None:
            val_loader.close()
    best = result.best_variables()
    result.checkpointer.close()
    policy = build_policy(model_type, config, best, norm_stats, control_hz=control_hz)
    policy_dir = _save_policy(policy, run_dir / POLICY_DIR)
    (run_dir / "split.json").write_text(json.dumps({k: v.tolist() for k, v in episodes.items()}, indent=2) + "\n")
    return TrainedPolicy(policy=policy, policy_dir=policy_dir, run_dir=run_dir, fit=result, split=episodes,
                         model_type=model_type, model_config=config, norm_stats=norm_stats)


def _training_kernels(module, config, train_config, run_dir: Path, resume: bool, mesh):
    """``config`` with its kernels resolved for the training mesh, or, resuming a run, the kernels it trained with
    (its ``config.json``), so a resumed run compiles the same program."""
    saved_path = run_dir / "config.json"
    if resume and saved_path.is_file():
        saved = json.loads(saved_path.read_text()).get("model_config") or {}
        if "kernels" in saved:
            kernels = type(config.kernels).coerce(saved["kernels"], f"{saved_path} model_config")
            return dataclasses.replace(config, kernels=kernels)
    config = module.resolve_kernels(config, compute_dtype=train_config.compute_dtype, devices=mesh.devices.flat)
    logger.info("training %s with kernels %s", module.MODEL_TYPE, dataclasses.asdict(config.kernels))
    return config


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
    from jaxact.models.checkpoint import Checkpointer, CheckpointError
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
    module = registry.model_module(model_type, source=str(config_path))
    config = registry.config_from_dict(model_type, run_config.get("model_config") or {},
                                       source=f"{config_path} model_config")
    train_config = dataclass_from_dict(TrainConfig, run_config.get("train_config") or {},
                                       source=f"{config_path} train_config")
    norm_stats = load_norm_stats(run_dir / "norm_stats.json")
    # Parameter shapes only (no backbone file is read); the statistics are checkpointed with the variables.
    shapes = jax.eval_shape(lambda key: module.init(key, config), jax.random.key(0))
    random_variables = jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)
    optimizer = make_optimizer(train_config)
    checkpointer = Checkpointer(run_dir / CHECKPOINT_DIR, keep=train_config.keep_checkpoints,
                                keep_best=train_config.keep_best)
    try:
        chosen = step
        if chosen is None:
            best = checkpointer.best_step()
            chosen = best if best is not None else checkpointer.latest_step()
        template = create_train_state(with_norm_stats(random_variables, norm_stats), optimizer, train_config.seed)
        try:
            state, _, _ = checkpointer.restore(template, step=chosen)
        except CheckpointError as err:
            # Runs saved before the statistics travelled with the variables hold none in their checkpoints.
            try:
                old_layout = create_train_state(random_variables, optimizer, train_config.seed)
                state, _, _ = checkpointer.restore(old_layout, step=chosen)
            except CheckpointError:
                raise err from None
    finally:
        checkpointer.close()
    control_hz = run_config.get("control_hz")  # None for runs made before the rate was recorded
    return build_policy(model_type, config, jax.device_get(state.variables()), norm_stats, execution,
                        control_hz=control_hz)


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
            from jaxact.models.lerobot_io import load_lerobot

            return load_lerobot(candidate, execution)
    if (path / "checkpoints").is_dir():
        return policy_from_checkpoint(path, execution=execution)
    raise PolicyError(f"{path}: holds no {POLICY_CONFIG_FILE}, {POLICY_DIR}/{POLICY_CONFIG_FILE}, LeRobot "
                      "model.safetensors + config.json, or checkpoints/; expected a saved policy, a training run "
                      "or a LeRobot pretrained_model folder")
