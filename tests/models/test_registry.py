"""The model interface: every registered model module provides the same names, the pipeline trains, saves and
reloads any of them with no code of its own, and interop sits above the models."""

import ast
import dataclasses
import functools
import inspect
import types
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxact.features import ACTION, ACTION_IS_PAD, OBS_STATE
from jaxact.models import normalize, pipeline, registry
from jaxact.models.kernels import KernelConfig
from jaxact.models.policy import Execution, Policy, PolicyError
from jaxact.models.train import TrainConfig

DATASET = Path(__file__).parents[1] / "fixtures" / "datasets" / "lerobot06_v30_av1"  # 3 episodes, 38 frames
MODELS_DIR = Path(__file__).parents[2] / "jaxact" / "models"
INTERFACE = ("init", "dataset_norm_stats", "loss", "chunk", "execution", "camera_sizes", "config_for_dataset",
             "resolve_kernels")


@pytest.mark.parametrize("model_type", sorted(registry.MODELS))
def test_every_model_module_provides_the_interface(model_type):
    module = registry.model_module(model_type)
    assert module.MODEL_TYPE == model_type and dataclasses.is_dataclass(module.Config)
    for name in INTERFACE:
        assert callable(getattr(module, name)), name
        protocol = inspect.signature(getattr(registry.ModelModule, name))
        params = [p for p in protocol.parameters.values() if p.name != "self"]
        got = inspect.signature(getattr(module, name)).parameters
        for p in params:  # the protocol's arguments, with the same kinds (positional / keyword-only)
            assert p.name in got and got[p.name].kind == p.kind, (name, p.name)
    for field in ("image_keys", "state_dim", "action_dim", "chunk_size", "kernels"):
        assert field in {f.name for f in dataclasses.fields(module.Config)}
    assert callable(registry.train_preset(model_type))


def test_no_model_module_imports_interop_the_registry_or_training():
    above = {"jaxact.models.lerobot_io", "jaxact.models.torchvision_io", "jaxact.models.registry",
             "jaxact.models.pipeline", "jaxact.models.train", "jaxact.models.checkpoint"}
    for model_type in registry.MODELS:
        path = MODELS_DIR / f"{registry.model_module(model_type).__name__.rsplit('.', 1)[1]}.py"
        imported = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module:
                imported |= {node.module} | {f"{node.module}.{a.name}" for a in node.names}
            elif isinstance(node, ast.Import):
                imported |= {a.name for a in node.names}
        assert not imported & above, (path.name, imported & above)


# ------------------------------------------------------------------------------------------ a third model
@dataclasses.dataclass(frozen=True)
class LinearConfig:
    """A linear chunk model over the state (no cameras): what a new model file holds, in a few lines."""

    state_dim: int = 6
    action_dim: int = 6
    image_keys: tuple[str, ...] = ()
    chunk_size: int = 2
    kernels: KernelConfig = KernelConfig()  # it runs none of them

    def __post_init__(self):
        object.__setattr__(self, "image_keys", tuple(self.image_keys))


def _linear_module() -> types.ModuleType:
    module = types.ModuleType("linear_model")
    module.MODEL_TYPE, module.Config = "linear", LinearConfig

    def init(rng, config, *, backbone=None):
        del backbone
        shape = (config.state_dim, config.chunk_size * config.action_dim)
        return {"params": {"w": 0.01 * jax.random.normal(rng, shape, jnp.float32)}}

    def dataset_norm_stats(dataset_stats, config):
        return {key: dict(dataset_stats[key]) for key in (OBS_STATE, ACTION)}

    def chunk_normalised(variables, obs, config):
        state = normalize.normalize(jnp.asarray(obs[OBS_STATE], jnp.float32),
                                    normalize.stats_of(variables, OBS_STATE, "linear"))
        out = state @ variables["params"]["w"]
        return out.reshape(out.shape[0], config.chunk_size, config.action_dim)

    def chunk(variables, obs, *, config):
        return normalize.unnormalize(chunk_normalised(variables, obs, config),
                                     normalize.stats_of(variables, ACTION, "linear"))

    def loss(variables, batch, rng, train=True, *, config):
        del rng, train
        target = jnp.asarray(batch[ACTION], jnp.float32)[:, :config.chunk_size]
        valid = ~jnp.asarray(batch[ACTION_IS_PAD], bool)[:, :config.chunk_size, None]
        error = chunk(variables, batch, config=config) - target
        count = jnp.maximum(1.0, valid.sum() * config.action_dim)
        mae = jnp.sum(jnp.abs(error) * valid) / count
        stats = normalize.stats_of(variables, ACTION, "linear")
        normalised = normalize.normalize(target, stats)
        mse = jnp.sum((chunk_normalised(variables, batch, config) - normalised) ** 2 * valid) / count
        return mse, {"mae": mae}

    def execution(config):
        return Execution(n_action_steps=config.chunk_size)

    def config_for_dataset(base, overrides, *, camera_shapes, backbone_weights=None):
        del camera_shapes, backbone_weights
        return LinearConfig(**{**base, "image_keys": (), **overrides})

    def resolve_kernels(config, *, compute_dtype=None, devices=None, strict=True):
        return config

    for fn in (init, dataset_norm_stats, loss, chunk, execution, config_for_dataset, resolve_kernels):
        setattr(module, fn.__name__, fn)
    return module


def test_a_new_model_is_one_module_and_one_registry_line(tmp_path, monkeypatch):
    monkeypatch.setitem(registry.MODELS, "linear", registry.ModelEntry(_linear_module(), "act_study"))
    trained = pipeline.train_policy(DATASET, tmp_path / "run", model_type="linear", model_overrides={},
                                    train_config=TrainConfig.act_study(steps=3, batch_size=2, log_every=1,
                                                                       eval_every=3, lr=1e-2, backbone_lr=1e-2),
                                    split=(2, 1, 0), progress=False)
    assert trained.fit.step == 3 and trained.fit.best_step == 3 and np.isfinite(trained.fit.best_val_mae)
    loaded = pipeline.load_policy(tmp_path / "run")
    assert isinstance(loaded, Policy) and loaded.model_type == "linear" and loaded.model_config == LinearConfig()
    obs = {OBS_STATE: np.linspace(-30, 30, 12, dtype=np.float32).reshape(2, 6)}
    np.testing.assert_array_equal(loaded.predict_chunk(obs), trained.policy.predict_chunk(obs))
    assert loaded.predict_chunk(obs).shape == (2, 2, 6)
    # The run's checkpoint gives the same policy as the exported folder.
    from_checkpoint = pipeline.policy_from_checkpoint(tmp_path / "run")
    np.testing.assert_array_equal(from_checkpoint.predict_chunk(obs), loaded.predict_chunk(obs))
    # Each records the rate it was trained at: the dataset's fps.
    assert trained.policy.control_hz == loaded.control_hz == from_checkpoint.control_hz == 10.0
    assert loaded.with_execution(loaded.execution).control_hz == 10.0


def test_unknown_model_types_name_the_registered_ones(tmp_path):
    with pytest.raises(PolicyError, match=r"model_type 'vit' is unknown; expected one of \['act', 'bc', 'small_cnn'\]"):
        pipeline.train_policy(DATASET, tmp_path, model_type="vit", progress=False)
    with pytest.raises(PolicyError, match="unknown"):
        registry.config_from_dict("vit", {})


def test_statistics_travel_in_the_variables():
    from jaxact.models import bc

    config = bc.BCConfig.tiny()
    stats = {OBS_STATE: {"mean": np.full(6, 2.0), "std": np.full(6, 4.0), "min": np.zeros(6)},
             ACTION: {"mean": np.zeros(6), "std": np.ones(6)}}
    variables = normalize.with_norm_stats(bc.init(jax.random.key(0), config), stats)
    assert set(variables[normalize.NORM_STATS][OBS_STATE]) == {"mean", "std"}  # only what the model reads
    policy = registry.build_policy("bc", config, variables, stats)
    assert "min" in policy.norm_stats[OBS_STATE]  # every statistic is kept for saving
    loss = functools.partial(bc.loss, config=config)
    batch = {OBS_STATE: np.zeros((2, 6), np.float32), ACTION: np.zeros((2, 1, 6), np.float32),
             **{key: np.zeros((2, 32, 32, 3), np.uint8) for key in config.image_keys}}
    with pytest.raises(normalize.NormStatsError, match="no 'norm_stats' collection"):
        loss(bc.init(jax.random.key(0), config), batch, jax.random.key(0), False)


def test_policy_folders_saved_before_the_model_interface_still_load():
    # tests/fixtures/make_old_policy_fixtures.py: written by the code before variables carried their statistics
    # and configs their kernels.
    folder = Path(__file__).parents[1] / "fixtures" / "policies_before_model_interface"
    expected = np.load(folder / "expected.npz")
    obs = {key[len("obs."):]: expected[key] for key in expected.files if key.startswith("obs.")}
    for name in ("bc", "act"):
        policy = Policy.load(folder / f"{name}_tiny")
        assert policy.model_type == name and policy.model_config.kernels.stem_conv == "space_to_depth"
        assert set(policy.params[normalize.NORM_STATS]) == {OBS_STATE, ACTION}
        chunk = jax.jit(policy.model_chunk_fn)(policy.params, obs)  # the model's chunk on raw observations
        np.testing.assert_allclose(np.asarray(chunk), expected[f"{name}_chunk"], rtol=1e-6, atol=1e-6)


def test_a_policy_is_evaluated_with_cameras_at_the_sizes_its_model_was_trained_at():
    from jaxact.cli import TRAIN_MODELS, env_config_for_policy
    from jaxact.features import CAMERA_TOP, CAMERA_WRIST
    from jaxact.sim import EnvConfig, ScriptedExpert

    assert TRAIN_MODELS == registry.model_types()  # `jaxact train --model` offers every registered model
    configs = {
        "act": registry.model_module("act").Config(image_keys=(CAMERA_TOP, CAMERA_WRIST),
                                                   image_shapes=((72, 96), (48, 64))),
        "small_cnn": registry.model_module("small_cnn").Config(image_size=(60, 80)),
        "bc": registry.model_module("bc").Config(image_size=(224, 224)),
    }
    assert registry.camera_sizes("act", configs["act"]) == {CAMERA_TOP: (72, 96), CAMERA_WRIST: (48, 64)}
    assert registry.camera_sizes("small_cnn", configs["small_cnn"]) == {CAMERA_TOP: (60, 80), CAMERA_WRIST: (60, 80)}
    assert registry.camera_sizes("bc", configs["bc"]) == {}  # BC resizes inside the model: any size
    base = EnvConfig(top_size_hw=(96, 128), wrist_size_hw=(96, 128))
    rendered = {}
    for model_type, config in configs.items():
        policy = types.SimpleNamespace(model_type=model_type, model_config=config)
        env = env_config_for_policy(policy, base)
        rendered[model_type] = (env.top_size_hw, env.wrist_size_hw)
        assert env_config_for_policy(policy, base, image_size=(30, 40)).image_sizes == {"top": (30, 40),
                                                                                         "wrist": (30, 40)}
    assert rendered == {"act": ((72, 96), (48, 64)), "small_cnn": ((60, 80), (60, 80)),
                        "bc": ((96, 128), (96, 128))}
    assert env_config_for_policy(ScriptedExpert(), base) == base
