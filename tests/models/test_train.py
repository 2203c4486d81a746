"""The training step and loop: one compile, learning, bf16, data parallel, optimizer numerics, early stopping, logs."""

import functools
import json
from pathlib import Path
import sys

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from jaxact.features import CAMERA_TOP, CAMERA_WRIST
from jaxact.models import bc
from jaxact.models.bc import BCConfig
from jaxact.models.normalize import with_norm_stats
from jaxact.models.train import (
    TrainConfig,
    TrainConfigError,
    backbone_labels,
    clip_by_global_norm_torch,
    create_train_state,
    fit,
    global_norm,
    make_mesh,
    make_optimizer,
    make_train_step,
    read_metrics,
)
from jaxact.testing import BatchSpec, FakeLoader

BC_TINY = BCConfig.tiny()
SPEC = BatchSpec((CAMERA_TOP, CAMERA_WRIST), image_size=(32, 32), action_horizon=1)


def bc_variables(config=BC_TINY, seed=0):
    return with_norm_stats(bc.init(jax.random.key(seed), config), bc.dataset_norm_stats(SPEC.norm_stats(), config))


def bc_loss_fn(config=BC_TINY):
    return functools.partial(bc.loss, config=config)


def counting_loss_fn(counter):
    loss_fn = bc_loss_fn()

    def traced(variables, batch, rng, train):
        counter.append(train)  # runs only while jax traces
        return loss_fn(variables, batch, rng, train)

    return traced


def linear_loss_fn(variables, batch, rng, train):
    """A cheap stand-in model for loop mechanics: actions ~ state @ w, input dropout from ``rng`` when training."""
    state = batch["observation.state"] / 50.0
    if train:
        state = state * jax.random.bernoulli(rng, 0.9, state.shape) / 0.9
    predicted = state @ variables["params"]["w"]
    target = batch["action"][:, 0]
    mae = jnp.mean(jnp.abs(predicted - target))
    return jnp.mean((predicted - target) ** 2), {"mae": mae}


LINEAR_VARIABLES = {"params": {"w": jnp.zeros((6, 6), jnp.float32)}}


def tiny_state(config, seed=0):
    return create_train_state(bc_variables(seed=seed), make_optimizer(config), config.seed)


def test_fit_compiles_the_train_and_eval_steps_once(tmp_path):
    traces = []
    config = TrainConfig.bc_study(batch_size=4, steps=12, eval_every=4, save_every=100, log_every=3)
    loader = FakeLoader(SPEC, 4, seed=0)
    result = fit(config, counting_loss_fn(traces), bc_variables(), loader,
                 val_data=FakeLoader(SPEC, 4, seed=1, num_batches=2), run_dir=tmp_path, progress=False)
    assert result.step == 12
    assert traces.count(True) == 1 and traces.count(False) == 1
    records = read_metrics(tmp_path / "metrics.jsonl")
    assert [r["step"] for r in records if r["split"] == "train"] == [3, 6, 9, 12]
    assert [r["step"] for r in records if r["split"] == "val"] == [4, 8, 12]
    assert {"loss", "mae", "grad_norm", "param_norm", "steps_per_s"} <= set(records[0])
    # param_norm is the params' norm at the logged step (computed on demand, not inside every step).
    final = [r for r in records if r["split"] == "train"][-1]
    np.testing.assert_allclose(final["param_norm"], float(global_norm(result.state.params)), rtol=1e-6)
    assert (tmp_path / "loss.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    saved = json.loads((tmp_path / "config.json").read_text())
    assert saved["train_config"]["optimizer"] == "adam" and saved["train_config"]["batch_size"] == 4


def test_loss_decreases_on_a_fixed_batch():
    config = TrainConfig(lr=3e-3, backbone_lr=3e-3, steps=1)
    traces = []
    loss_fn = bc_loss_fn(BCConfig.tiny(dropout=0.0))
    step = make_train_step(lambda *args: traces.append(1) or loss_fn(*args), make_optimizer(config))
    state = step.place_state(tiny_state(config))
    batch = SPEC.fake_batch(np.random.default_rng(0), 8)
    losses = []
    for _ in range(30):
        state, metrics = step(state, batch)
        losses.append(float(metrics["loss"]))
    assert losses[-1] < 0.5 * losses[0]
    assert int(state.step) == 30
    assert len(traces) == 1  # compiled once for all 30 steps


def test_bfloat16_compute_keeps_float32_master_params():
    seen = []
    loss_fn = bc_loss_fn()

    def spying(variables, batch, rng, train):
        seen.append(jax.tree_util.tree_leaves(variables["params"])[0].dtype)
        return loss_fn(variables, batch, rng, train)

    config = TrainConfig(compute_dtype="bfloat16", lr=1e-3, backbone_lr=1e-3)
    step = make_train_step(spying, make_optimizer(config), compute_dtype=config.compute_dtype)
    state = step.place_state(tiny_state(config))
    batch = SPEC.fake_batch(np.random.default_rng(0), 8)
    for _ in range(3):
        state, metrics = step(state, batch)
    assert seen == [jnp.bfloat16]
    assert all(leaf.dtype == jnp.float32 for leaf in jax.tree_util.tree_leaves(state.params))
    assert all(np.isfinite(float(v)) for v in metrics.values())


def test_data_parallel_step_equals_the_single_device_step():
    assert jax.local_device_count() >= 2, "tests/conftest.py forces 2 host devices"
    config = TrainConfig(lr=1e-3, backbone_lr=1e-3)
    loss_fn = bc_loss_fn()
    batch = SPEC.fake_batch(np.random.default_rng(0), 8)
    results = []
    for data_parallel in (False, True):
        mesh = make_mesh(data_parallel)
        step = make_train_step(loss_fn, make_optimizer(config), mesh=mesh)
        state = step.place_state(tiny_state(config))
        for _ in range(3):
            state, metrics = step(state, batch)
        if data_parallel:
            assert len(state.params["head"]["dense_0"]["kernel"].sharding.device_set) == 2
        results.append((jax.device_get(state.params), float(metrics["loss"])))
    (single, single_loss), (parallel, parallel_loss) = results
    np.testing.assert_allclose(single_loss, parallel_loss, rtol=1e-5)
    jax.tree_util.tree_map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6), single, parallel)


def test_adamw_matches_torch_formula_with_clipping_and_backbone_lr():
    # One AdamW step from zero moments: p1 = p0 - lr * (wd * p0 + g_hat / (|g_hat| + eps)), with torch's clip
    # g_hat = g * min(1, 10 / (||g|| + 1e-6)).
    config = TrainConfig(lr=0.1, backbone_lr=0.01, weight_decay=0.5, grad_clip_norm=10.0)
    params = {"backbone_top": {"w": jnp.array([1.0, -2.0])}, "head": {"w": jnp.array([3.0])}}
    grads = {"backbone_top": {"w": jnp.array([12.0, 0.0])}, "head": {"w": jnp.array([-16.0])}}  # norm 20
    optimizer = make_optimizer(config)

    @jax.jit
    def one_update(params, grads):
        updates, _ = optimizer.update(grads, optimizer.init(params), params)
        return optax.apply_updates(params, updates)

    new = one_update(params, grads)
    scale = 10.0 / (20.0 + 1e-6)

    def torch_adamw(p, g, lr):
        g = g * scale
        return p - lr * 0.5 * p - lr * g / (np.abs(g) + 1e-8)

    np.testing.assert_allclose(new["backbone_top"]["w"], torch_adamw(np.array([1.0, -2.0]), np.array([12.0, 0.0]), 0.01),
                               rtol=1e-6)
    np.testing.assert_allclose(new["head"]["w"], torch_adamw(np.array([3.0]), np.array([-16.0]), 0.1), rtol=1e-6)
    assert backbone_labels(params) == {"backbone_top": {"w": "backbone"}, "head": {"w": "default"}}


def test_clip_takes_the_train_steps_grad_norm_only_when_it_sees_the_raw_gradients():
    grads = {"w": jnp.array([3.0, 4.0])}  # ||g|| = 5
    first = clip_by_global_norm_torch(1.0, first_in_chain=True)
    later = clip_by_global_norm_torch(1.0)
    # First in the chain: the step's norm is the norm of what the clip sees, so it is used as given.
    clipped, _ = first.update(grads, first.init(grads), global_grad_norm=jnp.float32(10.0))
    np.testing.assert_allclose(clipped["w"], [0.3, 0.4], rtol=1e-5)
    # Elsewhere (after another transformation) the raw gradients' norm would be wrong: it computes its own.
    scaled = optax.chain(optax.scale(2.0), later)
    clipped, _ = scaled.update(grads, scaled.init(grads), global_grad_norm=jnp.float32(5.0))
    np.testing.assert_allclose(clipped["w"], [0.6, 0.8], rtol=1e-5)  # ||2g|| = 10 -> scaled to norm 1
    for clip in (first, later):  # without the argument: its own norm
        np.testing.assert_allclose(clip.update(grads, clip.init(grads))[0]["w"], [0.6, 0.8], rtol=1e-5)


def test_global_norm_equals_optax_in_a_few_reductions_for_many_leaves():
    # 70 leaves of mixed shapes and dtypes: the norm (float32 sums, as optax's on float32 leaves), from 3
    # reductions (groups of 32) instead of 70.
    keys = jax.random.split(jax.random.PRNGKey(0), 70)
    tree = {f"layer_{i}": jax.random.normal(k, (i % 5 + 1, 3)).astype(jnp.bfloat16 if i % 2 else jnp.float32)
            for i, k in enumerate(keys)}
    flat = np.concatenate([np.asarray(leaf, np.float64).ravel() for leaf in jax.tree_util.tree_leaves(tree)])
    np.testing.assert_allclose(global_norm(tree), np.linalg.norm(flat), rtol=1e-6)
    f32_tree = jax.tree_util.tree_map(lambda leaf: leaf.astype(jnp.float32), tree)
    np.testing.assert_allclose(global_norm(tree), optax.global_norm(f32_tree), rtol=1e-6)
    reductions = [e for e in jax.make_jaxpr(global_norm)(tree).eqns if e.primitive.name == "reduce_sum"]
    assert len(reductions) == 3
    assert float(global_norm({})) == 0.0


def test_adam_preset_adds_l2_decay_to_the_gradient_like_torch_adam():
    config = TrainConfig.bc_study(weight_decay=0.5, lr=0.1, grad_clip_norm=None)
    params = {"w": jnp.array([2.0])}
    optimizer = make_optimizer(config)

    @jax.jit
    def one_update(params, grads):
        updates, _ = optimizer.update(grads, optimizer.init(params), params)
        return optax.apply_updates(params, updates)

    # torch Adam: g' = g + wd * p = 0.5 > 0, first step moves by -lr * sign(g')
    np.testing.assert_allclose(one_update(params, {"w": jnp.array([-0.5])})["w"], [1.9], rtol=1e-6)


def test_frozen_constants_are_never_updated():
    config = TrainConfig(lr=1e-2, backbone_lr=1e-2, weight_decay=0.1)
    variables = {"params": {"w": jnp.ones(3)}, "constants": {"running_mean": jnp.full(3, 5.0)}}

    def loss_fn(variables, batch, rng, train):
        loss = jnp.sum((variables["params"]["w"] * batch["x"] - variables["constants"]["running_mean"]) ** 2)
        return loss, {"mae": loss}

    step = make_train_step(loss_fn, make_optimizer(config))
    state = step.place_state(create_train_state(variables, make_optimizer(config), 0))
    for _ in range(3):
        state, _ = step(state, {"x": jnp.ones((2, 3))})
    np.testing.assert_array_equal(state.constants["constants"]["running_mean"], np.full(3, 5.0))
    assert not np.allclose(state.params["w"], 1.0)


def test_early_stopping_triggers_after_patience_evaluations(tmp_path):
    # A tiny lr and a min_delta of 1 (raw units): the validation MAE never improves by more after the first
    # evaluation, so patience 2 stops at the 3rd.
    config = TrainConfig.bc_study(batch_size=4, steps=1000, lr=1e-12, backbone_lr=1e-12, eval_every=2,
                                  save_every=1000, early_stopping_patience=2, early_stopping_min_delta=1.0,
                                  log_every=2)
    result = fit(config, linear_loss_fn, LINEAR_VARIABLES, FakeLoader(SPEC, 4),
                 val_data=FakeLoader(SPEC, 4, seed=5, num_batches=1), run_dir=tmp_path, progress=False)
    assert result.stopped_early and result.step == 6
    assert result.best_step == 2
    assert result.checkpointer.best_step() == 2  # the best checkpoint is kept beside the latest ones
    val = [r for r in read_metrics(tmp_path / "metrics.jsonl") if r["split"] == "val"]
    assert [r["step"] for r in val] == [2, 4, 6]


def test_should_stop_checkpoints_that_step_and_resume_ends_where_the_straight_run_did(tmp_path):
    # A time budget: should_stop(step) -> True at step 3 checkpoints step 3 (not a save step) and returns.
    config = TrainConfig.bc_study(batch_size=4, steps=6, log_every=1, save_every=100, eval_every=100,
                                  early_stopping_patience=None)
    straight = fit(config, linear_loss_fn, LINEAR_VARIABLES, FakeLoader(SPEC, 4), run_dir=tmp_path / "straight",
                   progress=False)
    stopped = fit(config, linear_loss_fn, LINEAR_VARIABLES, FakeLoader(SPEC, 4), run_dir=tmp_path / "budget",
                  progress=False, should_stop=lambda step: step == 3)
    assert stopped.step == 3 and stopped.checkpointer.latest_step() == 3
    resumed = fit(config, linear_loss_fn, LINEAR_VARIABLES, FakeLoader(SPEC, 4), run_dir=tmp_path / "budget",
                  progress=False, resume=True)
    assert resumed.step == 6
    np.testing.assert_array_equal(np.asarray(resumed.state.params["w"]), np.asarray(straight.state.params["w"]))
    losses = lambda run: [r["loss"] for r in read_metrics(tmp_path / run / "metrics.jsonl") if r["split"] == "train"]
    assert losses("budget") == losses("straight")


def test_progress_bar_reports_rate_and_eta(tmp_path, capsys):
    config = TrainConfig.bc_study(batch_size=4, steps=3, log_every=1, save_every=100, eval_every=100)
    with pytest.warns(UserWarning, match="no val_data"):  # bc_study stops early, which needs a validation split
        fit(config, linear_loss_fn, LINEAR_VARIABLES, FakeLoader(SPEC, 4), run_dir=tmp_path, progress=True)
    err = capsys.readouterr().err
    assert "3/3" in err and "<" in err  # tqdm's "elapsed<remaining" ETA


def test_requested_logger_that_is_not_installed_is_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "wandb", None)  # import wandb -> ImportError
    config = TrainConfig.bc_study(batch_size=4, steps=2, report_to=("wandb",), early_stopping_patience=None)
    with pytest.raises(TrainConfigError, match="pip install wandb"):
        fit(config, linear_loss_fn, LINEAR_VARIABLES, FakeLoader(SPEC, 4), run_dir=tmp_path, progress=False)
    with pytest.raises(TrainConfigError, match="unknown \\['mlflow'\\]"):
        TrainConfig(report_to=("mlflow",))


class _PoisonedLoader(FakeLoader):
    """A FakeLoader whose batch ``bad`` (0-based) holds NaN states: a corrupt sample injected at one step."""

    def __init__(self, spec, batch_size, bad):
        super().__init__(spec, batch_size, seed=0)
        self.bad = bad

    def batch(self, index):
        batch = super().batch(index)
        if index == self.bad:
            batch["observation.state"] = np.full_like(batch["observation.state"], np.nan)
        return batch


@pytest.mark.parametrize("bad_step", [1, 2, 3, 5])
def test_a_run_whose_loss_goes_non_finite_stops_and_keeps_only_finite_checkpoints(tmp_path, bad_step):
    # Checks at the log (every 3) and save (every 2) points the loop syncs at anyway; the NaN comes at every phase.
    from jaxact.models.checkpoint import Checkpointer
    from jaxact.models.train import TrainingDivergedError

    config = TrainConfig.bc_study(batch_size=4, steps=6, log_every=3, save_every=2, eval_every=100,
                                  early_stopping_patience=None)
    with pytest.raises(TrainingDivergedError, match=rf"step {bad_step}: the loss or the gradients are not finite"):
        fit(config, linear_loss_fn, LINEAR_VARIABLES, _PoisonedLoader(SPEC, 4, bad=bad_step - 1), run_dir=tmp_path,
            progress=False)
    checkpointer = Checkpointer(tmp_path / "checkpoints", keep=config.keep_checkpoints)
    steps = checkpointer.all_steps()
    assert steps == [s for s in (2, 4) if s < bad_step][-config.keep_checkpoints:]
    template = create_train_state(LINEAR_VARIABLES, make_optimizer(config), config.seed)
    for step in steps:
        state, _, _ = checkpointer.restore(template, step=step)
        assert all(np.isfinite(leaf).all() for leaf in jax.tree_util.tree_leaves(jax.device_get(state.params)))
    checkpointer.close()
    assert not (tmp_path / "loss.png").exists()  # the run did not finish


def test_a_diverging_pipeline_run_exports_no_policy(tmp_path):
    # `jaxact train ... --lr 1e8`: BC's loss is NaN from step 2. The run stops with the error; the step-1
    # checkpoint stays; no policy folder is written.
    from jaxact.models.pipeline import train_policy
    from jaxact.models.train import TrainingDivergedError

    config = TrainConfig.bc_study(steps=4, batch_size=2, log_every=4, save_every=1, eval_every=100, lr=1e8,
                                  backbone_lr=1e8, early_stopping_patience=None)
    with pytest.raises(TrainingDivergedError, match="lower TrainConfig.lr"):
        train_policy(DATASET, tmp_path, model_type="bc", model_overrides=dict(backbone="tiny", hidden_dims=(16,)),
                     train_config=config, split=(3, 0, 0), image_size=(32, 32), progress=False)
    assert not (tmp_path / "policy").exists()
    assert sorted(p.name for p in (tmp_path / "checkpoints").iterdir() if p.name.isdigit()) == ["1"]


def test_bad_settings_name_the_field():
    with pytest.raises(TrainConfigError, match="TrainConfig.batch_size"):
        TrainConfig(batch_size=0)
    for field, value in (("lr", 0.0), ("backbone_lr", 0.0), ("lr", float("nan")), ("lr", float("inf"))):
        with pytest.raises(TrainConfigError, match=rf"TrainConfig.{field} must be a finite number > 0"):
            TrainConfig(**{field: value})
    with pytest.raises(TrainConfigError, match="compute_dtype"):
        TrainConfig(compute_dtype="float16")
    with pytest.raises(TrainConfigError, match="optimizer"):
        TrainConfig(optimizer="sgd")


def test_presets_follow_the_study():
    act = TrainConfig.act_study()
    assert (act.optimizer, act.lr, act.backbone_lr, act.weight_decay, act.grad_clip_norm, act.batch_size,
            act.steps) == ("adamw", 1e-5, 1e-5, 1e-4, 10.0, 8, 100_000)
    bc = TrainConfig.bc_study()
    assert (bc.optimizer, bc.lr, bc.batch_size, bc.grad_clip_norm, bc.weight_decay) == ("adam", 1e-5, 32, 10.0, 0.0)
    assert bc.early_stopping_patience is not None


def test_one_act_preset_step_matches_lerobot_golden():
    # tests/fixtures/act/lerobot06_tiny/golden.npz "step.*": one lerobot-train update (clip_grad_norm_ 10, AdamW of
    # the ACT preset) for 18 parameters. The other parameters' gradients enter only through the global norm, so a
    # stand-in leaf carries the rest of it.
    from pathlib import Path

    golden = np.load(Path(__file__).parents[1] / "fixtures/act/lerobot06_tiny/golden.npz")
    names = [k[len("step.grad."):] for k in golden.files if k.startswith("step.grad.")]
    grads = {name: jnp.asarray(golden[f"step.grad.{name}"]) for name in names}
    params = {name: jnp.asarray(golden[f"step.param_before.{name}"]) for name in names}
    known = sum(float(np.sum(np.square(golden[f"step.grad.{name}"], dtype=np.float64))) for name in names)
    rest = np.sqrt(float(golden["step.grad_norm"]) ** 2 - known)
    grads["rest"], params["rest"] = jnp.asarray([rest], jnp.float32), jnp.zeros(1, jnp.float32)
    config = TrainConfig.act_study()
    assert (config.lr, config.weight_decay, config.grad_clip_norm, *config.betas, config.adam_eps) == pytest.approx(
        (float(golden["step.lr"]), float(golden["step.weight_decay"]), float(golden["step.grad_clip_norm"]),
         *map(float, golden["step.betas"]), float(golden["step.eps"])), rel=1e-6)
    optimizer = make_optimizer(config)

    @jax.jit
    def one_update(params, grads):
        updates, _ = optimizer.update(grads, optimizer.init(params), params)
        return optax.apply_updates(params, updates)

    after = one_update(params, grads)
    for name in names:
        np.testing.assert_allclose(after[name], golden[f"step.param_after.{name}"], rtol=1e-6, atol=1e-9,
                                   err_msg=name)


def run_example(name, argv):
    """Run examples/<name>.py's main(argv) in this process (as `python examples/<name>.py ...` would)."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).parents[2] / "examples" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(f"example_{name}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.main(argv)


DATASET = str(Path(__file__).parents[1] / "fixtures" / "datasets" / "lerobot06_v30_av1")  # 3 episodes, 38 frames


def test_train_bc_example_end_to_end_and_resume(tmp_path):
    from jaxact.models.policy import Policy

    def argv(run_dir, steps):
        return [DATASET, "--run-dir", str(run_dir), "--tiny", "--batch-size", "4", "--image-size", "32", "32",
                "--split", "1", "1", "1", "--eval-every", "2", "--save-every", "2", "--log-every", "1",
                "--no-progress", "--steps", str(steps)]

    interrupted, straight = tmp_path / "interrupted", tmp_path / "straight"
    summary = run_example("train_bc", argv(interrupted, 2))
    assert summary["steps"] == 2 and summary["best_step"] == 2
    resumed = run_example("train_bc", argv(interrupted, 4) + ["--resume"])  # continues the same run to step 4
    assert resumed["steps"] == 4
    resumed_records = [r for r in read_metrics(interrupted / "metrics.jsonl") if r["split"] == "train"]
    assert [r["step"] for r in resumed_records] == [1, 2, 3, 4]
    # The same 4 steps without the interruption give the same numbers: the real Loader's position was restored.
    uninterrupted = run_example("train_bc", argv(straight, 4))
    straight_records = [r for r in read_metrics(straight / "metrics.jsonl") if r["split"] == "train"]
    assert [r["loss"] for r in straight_records] == [r["loss"] for r in resumed_records]
    assert uninterrupted["best_step"] == resumed["best_step"]
    assert (straight / "policy" / "params.msgpack").read_bytes() == (interrupted / "policy" / "params.msgpack").read_bytes()
    policy = Policy.load(resumed["policy"])
    batch = SPEC.fake_batch(np.random.default_rng(0), 2)
    policy.reset()
    assert policy.select_action(batch).shape == (2, 6)
    assert policy.execution.ema_alpha == 0.5


def test_train_act_example_end_to_end(tmp_path):
    # As a user runs it: a command line. ResNet-18 + transformer compile slowly on a CPU, so this process compiles
    # with XLA's LLVM optimisation off (same program, same results up to float rounding; about half the time).
    import os
    import subprocess

    from jaxact.models.policy import Policy

    env = dict(os.environ, XLA_FLAGS=(os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0"))
    command = [sys.executable, "examples/train_act.py", DATASET, "--run-dir", str(tmp_path), "--tiny", "--steps", "2",
               "--batch-size", "2", "--image-size", "32", "32", "--split", "3", "0", "0", "--log-every", "1",
               "--no-progress"]
    done = subprocess.run(command, cwd=Path(__file__).parents[2], env=env, capture_output=True, text=True,
                          timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    summary = json.loads(done.stdout.strip().splitlines()[-1])
    assert summary["steps"] == 2 and summary["best_step"] is None  # no validation split: the final state
    records = read_metrics(tmp_path / "metrics.jsonl")
    assert [r["step"] for r in records] == [1, 2] and {"l1_loss", "kld_loss"} <= set(records[0])
    assert (tmp_path / "loss.png").exists() and (tmp_path / "norm_stats.json").exists()
    policy = Policy.load(summary["policy"])
    assert (policy.spec.chunk_size, policy.execution.n_action_steps, policy.model_type) == (10, 10, "act")
