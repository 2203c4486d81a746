"""LeRobot ACT checkpoints <-> jaxact: ``load_lerobot(path)`` and ``save_lerobot(policy, path)``.

A LeRobot ``pretrained_model/`` folder holds:

* ``config.json``: the draccus-encoded ``ACTConfig`` (``"type": "act"``, ``input_features``, ``output_features``,
  ``normalization_mapping``, the hyper-parameters);
* ``model.safetensors``: the ``state_dict`` (234 tensors for the default config, under ``model.*``);
* LeRobot >= 0.4: ``policy_preprocessor.json`` + ``policy_preprocessor_step_3_normalizer_processor.safetensors``
  and ``policy_postprocessor.json`` + ``policy_postprocessor_step_0_unnormalizer_processor.safetensors`` with
  the statistics as flat ``"<feature>.<stat>"`` tensors;
* LeRobot <= 0.3 (the legacy layout): no processor files; the statistics are buffers inside the weights
  (``normalize_inputs.buffer_<key with _>.{mean,std}``, ``normalize_targets.buffer_action.*``,
  ``unnormalize_outputs.buffer_action.*``).

Tensor names map to the Flax tree as: Linear ``weight (out, in)`` -> ``kernel (in, out)``; the 1x1 image
projection conv ``(D, 512, 1, 1)`` -> ``(512, D)``; LayerNorm ``weight`` -> ``scale``; Embedding ``weight`` ->
``embedding``; ``in_proj_weight (3D, D)`` -> ``query/key/value`` ``kernel (D, H, D/H)`` (rows split in q, k, v
order), ``in_proj_bias`` -> ``bias (H, D/H)``; ``out_proj.weight (D, D)`` -> ``out.kernel (H, D/H, D)``; the
ResNet as :mod:`jaxact.models.resnet`; ``vae_encoder_pos_enc (1, S+2, D)`` -> constant ``(S+2, D)``.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax
import numpy as np

from jaxact.features import ACTION, OBS_STATE
from jaxact.models import act
from jaxact.models.act import OBS_ENV_STATE, ACTConfig, ACTConfigError
from jaxact.models.normalize import NORM_EPS, with_norm_stats
from jaxact.models.policy import Execution, Policy
from jaxact.models.registry import build_policy
from jaxact.models.resnet import CONSTANTS
from jaxact.models.torchvision_io import flax_to_torchvision, torchvision_to_flax
from jaxact.models.tensor_files import TensorFileError, read_safetensors, write_safetensors

__all__ = [
    "LeRobotCheckpointError",
    "config_from_lerobot",
    "config_to_lerobot",
    "torch_state_dict_to_flax",
    "flax_to_torch_state_dict",
    "read_lerobot",
    "load_lerobot",
    "save_lerobot",
]

CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
PREPROCESSOR_FILE = "policy_preprocessor.json"
POSTPROCESSOR_FILE = "policy_postprocessor.json"
NORMALIZER_STATE_FILE = "policy_preprocessor_step_3_normalizer_processor.safetensors"
UNNORMALIZER_STATE_FILE = "policy_postprocessor_step_0_unnormalizer_processor.safetensors"

# PreTrainedConfig fields that carry no model meaning for jaxact (accepted on read, written with these values).
_PRETRAINED_FIELDS = {
    "device": "cpu",
    "use_amp": False,
    "use_peft": False,
    "push_to_hub": False,
    "repo_id": None,
    "private": None,
    "tags": None,
    "license": None,
    "pretrained_path": None,
    "pretrained_revision": None,
}
# ACTConfig hyper-parameters, in the order LeRobot writes them after the PreTrainedConfig fields.
_ACT_FIELDS = (
    "chunk_size", "n_action_steps", "normalization_mapping", "vision_backbone", "pretrained_backbone_weights",
    "replace_final_stride_with_dilation", "pre_norm", "dim_model", "n_heads", "dim_feedforward",
    "feedforward_activation", "n_encoder_layers", "n_decoder_layers", "use_vae", "latent_dim",
    "n_vae_encoder_layers", "temporal_ensemble_coeff", "dropout", "kl_weight", "optimizer_lr",
    "optimizer_weight_decay", "optimizer_lr_backbone",
)
_LEGACY_PREFIXES = ("normalize_inputs.", "normalize_targets.", "unnormalize_outputs.")


class LeRobotCheckpointError(ValueError):
    """A LeRobot checkpoint folder or file that is missing, inconsistent or not an ACT policy."""


# ------------------------------------------------------------------------------------------------ config


def _read_json(path: Path) -> Any:
    if not path.is_file():
        raise LeRobotCheckpointError(f"{path}: missing")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise LeRobotCheckpointError(f"{path}: not valid JSON ({err})") from None


def config_from_lerobot(path_or_dict: str | os.PathLike | Mapping[str, Any]) -> ACTConfig:
    """An :class:`ACTConfig` from LeRobot's ``config.json`` (a path to the file or its folder, or the dict)."""
    if isinstance(path_or_dict, Mapping):
        data, source = dict(path_or_dict), "config.json"
    else:
        path = Path(path_or_dict)
        path = path / CONFIG_FILE if path.is_dir() else path
        data, source = _read_json(path), str(path)
    if not isinstance(data, dict):
        raise ACTConfigError(f"{source}: expected a JSON object")
    if data.get("type") != "act":
        raise ACTConfigError(f"{source}: field 'type' is {data.get('type')!r}; expected 'act'")
    if "input_shapes" in data or "input_features" not in data:
        raise ACTConfigError(f"{source}: no 'input_features' (the pre-0.1 'input_shapes' layout is not supported)")
    known = {"type", "n_obs_steps", "input_features", "output_features", *_PRETRAINED_FIELDS, *_ACT_FIELDS}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ACTConfigError(f"{source}: unknown ACT config field(s) {unknown}")
    kwargs: dict[str, Any] = {name: data[name] for name in _ACT_FIELDS if name in data}
    if "n_obs_steps" in data:
        kwargs["n_obs_steps"] = data["n_obs_steps"]
    if "normalization_mapping" in kwargs:
        mapping = kwargs["normalization_mapping"]
        if not isinstance(mapping, Mapping):
            raise ACTConfigError(f"{source}: normalization_mapping must be an object, got {mapping!r}")
        kwargs["normalization_mapping"] = tuple((str(k), str(v)) for k, v in mapping.items())
    image_keys, image_shapes = [], []
    state_dim = env_dim = action_dim = None

    def features(name: str) -> dict:
        value = data.get(name)
        if not isinstance(value, Mapping):
            raise ACTConfigError(f"{source}: {name} must be an object of {{key: {{type, shape}}}}, got {value!r}")
        return value

    for key, feature in features("input_features").items():
        ftype, shape = feature.get("type"), list(feature.get("shape", []))
        if ftype == "VISUAL":
            if len(shape) != 3 or shape[0] != 3:
                raise ACTConfigError(f"{source}: input_features[{key!r}].shape={shape}; expected [3, H, W]")
            image_keys.append(key)
            image_shapes.append((int(shape[1]), int(shape[2])))
        elif ftype == "STATE" and key == OBS_STATE:
            state_dim = int(shape[0])
        elif ftype == "ENV" and key == OBS_ENV_STATE:
            env_dim = int(shape[0])
        else:
            raise ACTConfigError(f"{source}: input_features[{key!r}] of type {ftype!r} is not an input ACT reads")
    for key, feature in features("output_features").items():
        if key != ACTION or feature.get("type") != "ACTION":
            raise ACTConfigError(f"{source}: output_features[{key!r}] is not ACT's 'action' output")
        action_dim = int(list(feature["shape"])[0])
    if state_dim is None:
        raise ACTConfigError(f"{source}: input_features has no {OBS_STATE!r} (LeRobot's ACT needs it)")
    if action_dim is None:
        raise ACTConfigError(f"{source}: output_features has no {ACTION!r}")
    kwargs.update(state_dim=state_dim, action_dim=action_dim, image_keys=tuple(image_keys),
                  image_shapes=tuple(image_shapes), env_state_dim=env_dim or 0)
    try:
        return ACTConfig(**kwargs)
    except TypeError as err:
        raise ACTConfigError(f"{source}: {err}") from None
    except ACTConfigError as err:
        raise ACTConfigError(f"{source}: {err}") from None


def _features_json(config: ACTConfig) -> tuple[dict, dict]:
    inputs = {OBS_STATE: {"type": "STATE", "shape": [config.state_dim]}}
    if config.env_state_dim:
        inputs[OBS_ENV_STATE] = {"type": "ENV", "shape": [config.env_state_dim]}
    for key, (h, w) in zip(config.image_keys, config.image_shapes):
        inputs[key] = {"type": "VISUAL", "shape": [3, h, w]}
    return inputs, {ACTION: {"type": "ACTION", "shape": [config.action_dim]}}


def config_to_lerobot(config: ACTConfig) -> dict:
    """LeRobot 0.6.1's ``config.json`` dict for ``config`` (same keys and order as ``save_pretrained`` writes)."""
    inputs, outputs = _features_json(config)
    out: dict[str, Any] = {"type": "act", "n_obs_steps": config.n_obs_steps, "input_features": inputs,
                           "output_features": outputs, **_PRETRAINED_FIELDS}
    for name in _ACT_FIELDS:
        value = getattr(config, name)
        out[name] = dict(value) if name == "normalization_mapping" else value
    return out


# --------------------------------------------------------------------------------------- weight mapping


def _torch_layout(config: ACTConfig) -> list[tuple[str, tuple[str, ...], str]]:
    """(torch key without 'model.', Flax path in params (or constants), kind) for every non-backbone tensor."""
    entries: list[tuple[str, tuple[str, ...], str]] = []

    def linear(torch_name: str, flax_path: tuple[str, ...]):
        entries.append((f"{torch_name}.weight", (*flax_path, "kernel"), "linear"))
        entries.append((f"{torch_name}.bias", (*flax_path, "bias"), "copy"))

    def norm(torch_name: str, flax_path: tuple[str, ...]):
        entries.append((f"{torch_name}.weight", (*flax_path, "scale"), "copy"))
        entries.append((f"{torch_name}.bias", (*flax_path, "bias"), "copy"))

    def attention(torch_name: str, flax_path: tuple[str, ...]):
        entries.append((f"{torch_name}.in_proj_weight", flax_path, "in_proj_weight"))
        entries.append((f"{torch_name}.in_proj_bias", flax_path, "in_proj_bias"))
        entries.append((f"{torch_name}.out_proj.weight", (*flax_path, "out", "kernel"), "out_proj"))
        entries.append((f"{torch_name}.out_proj.bias", (*flax_path, "out", "bias"), "copy"))

    def encoder_layers(torch_name: str, flax_name: str, count: int, decoder: bool = False):
        for i in range(count):
            t, f = f"{torch_name}.layers.{i}", (flax_name, f"layers_{i}")
            attention(f"{t}.self_attn", (*f, "self_attn"))
            if decoder:
                attention(f"{t}.multihead_attn", (*f, "multihead_attn"))
            linear(f"{t}.linear1", (*f, "ffn", "linear1"))
            linear(f"{t}.linear2", (*f, "ffn", "linear2"))
            for n in (1, 2, 3) if decoder else (1, 2):
                norm(f"{t}.norm{n}", (*f, f"norm{n}"))

    if config.use_vae:
        entries.append(("vae_encoder_pos_enc", ("vae_encoder_pos_enc",), "pos_enc"))
        encoder_layers("vae_encoder", "vae_encoder", config.n_vae_encoder_layers)
        if config.pre_norm:
            norm("vae_encoder.norm", ("vae_encoder", "norm"))
        entries.append(("vae_encoder_cls_embed.weight", ("vae_encoder_cls_embed", "embedding"), "copy"))
        linear("vae_encoder_robot_state_input_proj", ("vae_encoder_robot_state_input_proj",))
        linear("vae_encoder_action_input_proj", ("vae_encoder_action_input_proj",))
        linear("vae_encoder_latent_output_proj", ("vae_encoder_latent_output_proj",))
    encoder_layers("encoder", "encoder", config.n_encoder_layers)
    if config.pre_norm:
        norm("encoder.norm", ("encoder", "norm"))
    encoder_layers("decoder", "decoder", config.n_decoder_layers, decoder=True)
    norm("decoder.norm", ("decoder", "norm"))
    linear("encoder_robot_state_input_proj", ("encoder_robot_state_input_proj",))
    if config.env_state_dim:
        linear("encoder_env_state_input_proj", ("encoder_env_state_input_proj",))
    linear("encoder_latent_input_proj", ("encoder_latent_input_proj",))
    if config.image_keys:
        entries.append(("encoder_img_feat_input_proj.weight", ("encoder_img_feat_input_proj", "kernel"), "conv1x1"))
        entries.append(("encoder_img_feat_input_proj.bias", ("encoder_img_feat_input_proj", "bias"), "copy"))
    entries.append(("encoder_1d_feature_pos_embed.weight", ("encoder_1d_feature_pos_embed", "embedding"), "copy"))
    entries.append(("decoder_pos_embed.weight", ("decoder_pos_embed", "embedding"), "copy"))
    linear("action_head", ("action_head",))
    return entries


def _set(tree: dict, path: tuple[str, ...], value) -> None:
    for key in path[:-1]:
        tree = tree.setdefault(key, {})
    tree[path[-1]] = value


def _get(tree, path: tuple[str, ...]):
    for key in path:
        tree = tree[key]
    return tree


def _expected_shapes(config: ACTConfig) -> tuple[dict, dict]:
    shapes = jax.eval_shape(lambda key: act.init(key, config), jax.random.key(0))
    return shapes["params"], shapes[CONSTANTS]


def torch_state_dict_to_flax(tensors: Mapping[str, np.ndarray], config: ACTConfig,
                             source: str = WEIGHTS_FILE) -> dict:
    """Variables ``{"params", "constants"}`` from LeRobot's ``model.*`` tensors. Missing, unexpected or misshapen keys raise,
    naming ``source`` and the key (legacy ``normalize_*`` buffers are skipped: see :func:`read_lerobot`)."""
    heads, head_dim = config.n_heads, config.dim_model // config.n_heads
    d = config.dim_model
    params: dict = {}
    constants: dict = {}
    used: set[str] = set()
    missing: list[str] = []
    for name, path, kind in _torch_layout(config):
        key = f"model.{name}"
        if key not in tensors:
            missing.append(key)
            continue
        used.add(key)
        value = np.asarray(tensors[key], np.float32)
        if kind == "pos_enc":
            _set(constants, path, value.reshape(value.shape[-2:]))
        elif kind == "linear":
            _set(params, path, value.T)
        elif kind == "conv1x1":
            _set(params, path, value.reshape(value.shape[:2]).T)
        elif kind == "out_proj":
            _set(params, path, value.T.reshape(heads, head_dim, d))
        elif kind == "in_proj_weight":
            if value.shape != (3 * d, d):
                raise LeRobotCheckpointError(f"{source}: {key} has shape {value.shape}; expected {(3 * d, d)}")
            for part, sub in zip(np.split(value, 3, axis=0), ("query", "key", "value")):
                _set(params, (*path, sub, "kernel"), part.T.reshape(d, heads, head_dim))
        elif kind == "in_proj_bias":
            if value.shape != (3 * d,):
                raise LeRobotCheckpointError(f"{source}: {key} has shape {value.shape}; expected {(3 * d,)}")
            for part, sub in zip(np.split(value, 3), ("query", "key", "value")):
                _set(params, (*path, sub, "bias"), part.reshape(heads, head_dim))
        else:
            _set(params, path, value)
    if config.image_keys:
        backbone = {k: v for k, v in tensors.items() if k.startswith("model.backbone.")}
        try:
            resnet = torchvision_to_flax(backbone, prefix="model.backbone.", source=source)
        except ValueError as err:
            raise LeRobotCheckpointError(str(err)) from None
        params["backbone"] = resnet["params"]
        constants["backbone"] = resnet[CONSTANTS]
        used.update(k for k in backbone if not k.endswith("num_batches_tracked"))
    if missing:
        raise LeRobotCheckpointError(f"{source}: missing {len(missing)} tensor(s) for this config, e.g. {missing[:5]}")
    unexpected = sorted(k for k in tensors if k not in used and not k.startswith(_LEGACY_PREFIXES)
                        and not k.endswith("num_batches_tracked"))
    if unexpected:
        raise LeRobotCheckpointError(f"{source}: unexpected tensor(s) for this config: {unexpected[:5]}")
    want_params, want_constants = _expected_shapes(config)
    for tree, want, collection in ((params, want_params, "params"), (constants, want_constants, CONSTANTS)):
        got_paths = {jax.tree_util.keystr(p): v.shape for p, v in jax.tree_util.tree_leaves_with_path(tree)}
        want_paths = {jax.tree_util.keystr(p): v.shape for p, v in jax.tree_util.tree_leaves_with_path(want)}
        if got_paths.keys() != want_paths.keys():
            diff = sorted(set(got_paths) ^ set(want_paths))
            raise LeRobotCheckpointError(f"{source}: the {collection} tree does not match the config at {diff[:5]}")
        for p, shape in want_paths.items():
            if got_paths[p] != shape:
                raise LeRobotCheckpointError(f"{source}: {collection}{p} has shape {got_paths[p]} from the checkpoint; "
                                             f"the config needs {shape}")
    return {"params": params, CONSTANTS: constants}


def flax_to_torch_state_dict(variables: Mapping[str, Any], config: ACTConfig) -> dict[str, np.ndarray]:
    """The inverse of :func:`torch_state_dict_to_flax`: LeRobot's ``model.*`` tensors (float32, torch layouts)."""
    params, constants = variables["params"], variables[CONSTANTS]
    d = config.dim_model
    out: dict[str, np.ndarray] = {}
    host = lambda x: np.asarray(jax.device_get(x), np.float32)
    for name, path, kind in _torch_layout(config):
        key = f"model.{name}"
        if kind == "pos_enc":
            out[key] = host(_get(constants, path))[None]
        elif kind == "linear":
            out[key] = host(_get(params, path)).T
        elif kind == "conv1x1":
            out[key] = host(_get(params, path)).T[:, :, None, None]
        elif kind == "out_proj":
            out[key] = host(_get(params, path)).reshape(d, d).T
        elif kind == "in_proj_weight":
            out[key] = np.concatenate([host(_get(params, (*path, sub, "kernel"))).reshape(d, d).T
                                       for sub in ("query", "key", "value")], axis=0)
        elif kind == "in_proj_bias":
            out[key] = np.concatenate([host(_get(params, (*path, sub, "bias"))).reshape(d)
                                       for sub in ("query", "key", "value")])
        else:
            out[key] = host(_get(params, path))
    if config.image_keys:
        out.update(flax_to_torchvision({"params": params["backbone"], CONSTANTS: constants["backbone"]},
                                       prefix="model.backbone."))
    return {k: np.ascontiguousarray(v) for k, v in out.items()}


# --------------------------------------------------------------------------------------------- statistics


def _unflatten_stats(flat: Mapping[str, np.ndarray], source: str) -> dict[str, dict[str, np.ndarray]]:
    stats: dict[str, dict[str, np.ndarray]] = {}
    for name, value in flat.items():
        key, sep, stat = name.rpartition(".")
        if not sep:
            raise LeRobotCheckpointError(f"{source}: statistic {name!r} is not named '<feature>.<stat>'")
        stats.setdefault(key, {})[stat] = np.asarray(value, np.float32)
    return stats


def _processor_step(folder: Path, file_name: str, registry_name: str) -> tuple[dict, Path]:
    path = folder / file_name
    data = _read_json(path)
    for step in data.get("steps", []):
        if step.get("registry_name") == registry_name:
            config = step.get("config", {})
            eps = config.get("eps", NORM_EPS)
            if abs(float(eps) - NORM_EPS) > 1e-12:
                raise LeRobotCheckpointError(f"{path}: {registry_name} eps={eps}; jaxact implements {NORM_EPS}")
            if "state_file" not in step:
                raise LeRobotCheckpointError(f"{path}: step {registry_name!r} has no state_file (no statistics)")
            return config, folder / step["state_file"]
    raise LeRobotCheckpointError(f"{path}: no {registry_name!r} step")


def _check_norm_map(config: ACTConfig, norm_map: Mapping[str, str], source: Path) -> None:
    for feature_type in ("VISUAL", "STATE", "ACTION", "ENV"):
        if norm_map.get(feature_type, "IDENTITY") != config.norm_mode(feature_type):
            raise LeRobotCheckpointError(f"{source}: norm_map[{feature_type!r}]={norm_map.get(feature_type)!r} "
                                         f"differs from config.json's {config.norm_mode(feature_type)!r}")


def _read_processor_stats(folder: Path, config: ACTConfig) -> dict[str, dict[str, np.ndarray]]:
    pre_config, pre_state = _processor_step(folder, PREPROCESSOR_FILE, "normalizer_processor")
    post_config, post_state = _processor_step(folder, POSTPROCESSOR_FILE, "unnormalizer_processor")
    _check_norm_map(config, pre_config.get("norm_map", {}), folder / PREPROCESSOR_FILE)
    _check_norm_map(config, post_config.get("norm_map", {}), folder / POSTPROCESSOR_FILE)
    try:
        pre = _unflatten_stats(read_safetensors(pre_state), str(pre_state))
        post = _unflatten_stats(read_safetensors(post_state), str(post_state))
    except TensorFileError as err:
        raise LeRobotCheckpointError(str(err)) from None
    # Inputs are normalised with the preprocessor's statistics, outputs unnormalised with the postprocessor's.
    stats = dict(pre)
    if ACTION in post:
        for name in ("mean", "std"):
            if name in post[ACTION] and name in pre.get(ACTION, {}) and not np.array_equal(post[ACTION][name],
                                                                                         pre[ACTION][name]):
                raise LeRobotCheckpointError(f"{post_state}: action.{name} differs from {pre_state}'s; jaxact keeps "
                                             "one set of action statistics")
        stats[ACTION] = {**pre.get(ACTION, {}), **post[ACTION]}
    return stats


def _read_legacy_stats(tensors: Mapping[str, np.ndarray], config: ACTConfig,
                       source: str) -> dict[str, dict[str, np.ndarray]]:
    """The <= 0.3 normalisation buffers: normalize_inputs.buffer_<key with '_'>.{mean,std}, ... action."""
    stats: dict[str, dict[str, np.ndarray]] = {}
    for key, feature_type in config.feature_types().items():
        prefix = "unnormalize_outputs" if feature_type == "ACTION" else "normalize_inputs"
        buffer = f"{prefix}.buffer_{key.replace('.', '_')}"
        names = {name: f"{buffer}.{name}" for name in ("mean", "std", "min", "max")}
        found = {name: np.asarray(tensors[t], np.float32) for name, t in names.items() if t in tensors}
        if not found:
            continue
        if any(not np.all(np.isfinite(v)) for v in found.values()):
            raise LeRobotCheckpointError(f"{source}: {buffer} holds infinite values (LeRobot's placeholder for "
                                         "statistics that were never set)")
        stats[key] = found
    if ACTION in stats:
        target = {name: np.asarray(tensors[f"normalize_targets.buffer_action.{name}"], np.float32)
                  for name in ("mean", "std") if f"normalize_targets.buffer_action.{name}" in tensors}
        for name, value in target.items():
            if name in stats[ACTION] and not np.array_equal(value, stats[ACTION][name]):
                raise LeRobotCheckpointError(f"{source}: normalize_targets.buffer_action.{name} differs from "
                                             "unnormalize_outputs'; jaxact keeps one set of action statistics")
    return stats


def read_lerobot(path: str | os.PathLike) -> tuple[ACTConfig, dict, dict, dict[str, dict[str, np.ndarray]]]:
    """(config, variables, norm_stats) from a LeRobot ACT ``pretrained_model/`` folder (either layout): variables
    ``{"params", "constants", "norm_stats"}`` as :func:`jaxact.models.act.loss` / ``chunk`` take them, and every
    statistic of the processor files (or legacy buffers)."""
    folder = Path(path)
    if not folder.is_dir():
        raise LeRobotCheckpointError(f"{folder}: not a folder (expected a LeRobot pretrained_model/ directory)")
    config = config_from_lerobot(folder / CONFIG_FILE)
    weights = folder / WEIGHTS_FILE
    try:
        tensors = read_safetensors(weights)
    except TensorFileError as err:
        raise LeRobotCheckpointError(str(err)) from None
    variables = torch_state_dict_to_flax(tensors, config, source=str(weights))
    legacy = any(k.startswith(_LEGACY_PREFIXES) for k in tensors)
    if (folder / PREPROCESSOR_FILE).is_file():
        stats = _read_processor_stats(folder, config)
    elif legacy:
        stats = _read_legacy_stats(tensors, config, str(weights))
    else:
        raise LeRobotCheckpointError(f"{folder}: no {PREPROCESSOR_FILE} and no normalisation buffers in {WEIGHTS_FILE}"
                                     "; cannot tell how the policy normalises its inputs")
    for key, feature_type in config.feature_types().items():
        if config.norm_mode(feature_type) == "MEAN_STD" and not {"mean", "std"} <= set(stats.get(key, {})):
            raise LeRobotCheckpointError(f"{folder}: no mean/std statistics for {key!r} ({feature_type}, MEAN_STD)")
    return config, with_norm_stats(variables, stats), stats


def load_lerobot(path: str | os.PathLike, execution: Execution | None = None) -> Policy:
    """A jaxact :class:`~jaxact.models.policy.Policy` from a LeRobot ACT ``pretrained_model/`` folder.

    ``policy.predict_chunk(obs)`` equals LeRobot's preprocessor -> ``predict_action_chunk`` -> postprocessor on
    the same raw observation (images (B, H, W, 3) uint8 or [0, 1] float). ``execution`` defaults to the config's
    ``n_action_steps`` queue (or temporal ensembling when ``temporal_ensemble_coeff`` is set).
    """
    config, variables, stats = read_lerobot(path)
    return build_policy(act.MODEL_TYPE, config, variables, stats, execution)


# ------------------------------------------------------------------------------------------------ writing


def _flat_stats(norm_stats: Mapping[str, Mapping[str, Any]], config: ACTConfig) -> dict[str, np.ndarray]:
    visual = set(config.image_keys)
    flat = {}
    for key, stats in norm_stats.items():
        for name, value in stats.items():
            value = np.asarray(jax.device_get(value), np.float32)
            if key in visual and value.size == 3:
                value = value.reshape(3, 1, 1)
            elif value.ndim == 0:
                value = value.reshape(1)
            flat[f"{key}.{name}"] = value
    return flat


def _processor_json(name: str, steps: list[dict]) -> dict:
    return {"name": name, "steps": steps}


def save_lerobot(policy_or_variables, path: str | os.PathLike, config: ACTConfig | None = None, norm_stats=None,
                 overwrite: bool = False) -> Path:
    """Write a LeRobot 0.6 ``pretrained_model/`` folder that ``ACTPolicy.from_pretrained`` and the processors load.

    Pass an ACT Policy (:func:`load_lerobot`, ``registry.build_policy("act", ...)``), or ACT variables
    ``{"params", "constants"}`` with ``config`` and ``norm_stats``. Refuses to replace an existing ``config.json``
    unless ``overwrite``.
    """
    if isinstance(policy_or_variables, Policy):
        policy = policy_or_variables
        if policy.model_type != act.MODEL_TYPE:
            raise ACTConfigError(f"save_lerobot: policy.model_type is {policy.model_type!r}; expected 'act'")
        config = config or policy.model_config
        variables = policy.params
        norm_stats = policy.norm_stats if norm_stats is None else norm_stats
    else:
        variables = policy_or_variables
    if not isinstance(config, ACTConfig) or norm_stats is None or not {"params", CONSTANTS} <= set(variables):
        raise ACTConfigError("save_lerobot needs an ACTConfig, variables {'params', 'constants'} and the norm stats "
                             "(or an ACT Policy)")
    folder = Path(path)
    if (folder / CONFIG_FILE).exists() and not overwrite:
        raise LeRobotCheckpointError(f"{folder / CONFIG_FILE} exists; refusing to overwrite (pass overwrite=True)")
    folder.mkdir(parents=True, exist_ok=True)
    tensors = flax_to_torch_state_dict(variables, config)
    flat = _flat_stats(norm_stats, config)
    inputs, outputs = _features_json(config)
    norm_map = {ftype: config.norm_mode(ftype) for ftype, _ in config.normalization_mapping}
    device = {"registry_name": "device_processor", "config": {"device": "cpu", "float_dtype": None}}
    pre = _processor_json("policy_preprocessor", [
        {"registry_name": "rename_observations_processor", "config": {"rename_map": {}}},
        {"registry_name": "to_batch_processor", "config": {}},
        device,
        {"registry_name": "normalizer_processor",
         "config": {"eps": NORM_EPS, "features": {**inputs, **outputs}, "norm_map": norm_map},
         "state_file": NORMALIZER_STATE_FILE},
    ])
    post = _processor_json("policy_postprocessor", [
        {"registry_name": "unnormalizer_processor",
         "config": {"eps": NORM_EPS, "features": outputs, "norm_map": norm_map},
         "state_file": UNNORMALIZER_STATE_FILE},
        device,
    ])
    write_safetensors(folder / WEIGHTS_FILE, tensors)
    write_safetensors(folder / NORMALIZER_STATE_FILE, flat)
    write_safetensors(folder / UNNORMALIZER_STATE_FILE, flat)
    (folder / PREPROCESSOR_FILE).write_text(json.dumps(pre, indent=2) + "\n")
    (folder / POSTPROCESSOR_FILE).write_text(json.dumps(post, indent=2) + "\n")
    (folder / CONFIG_FILE).write_text(json.dumps(config_to_lerobot(config), indent=4) + "\n")
    return folder
