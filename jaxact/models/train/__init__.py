"""Training: a pure, once-compiled, data-parallel ``train_step``, an ``eval_step`` and the ``fit`` loop.

Modules: ``config`` (``TrainConfig``), ``optimizer`` (``make_optimizer``), ``step`` (``TrainState``,
``make_train_step``, ``make_eval_step``, ``evaluate``), ``loop`` (``fit``), ``metrics`` (``metrics.jsonl``, other
sinks, ``loss.png``), ``data`` (``dataset_loaders``) and ``args`` (the examples' command-line flags); every public
name is importable from here. Loader-shaped fakes for tests are in :mod:`jaxact.testing`.

```python
config = TrainConfig.bc_study()                       # or TrainConfig.act_study(), .replace(steps=...)
norm_stats = bc.dataset_norm_stats(loader.norm_stats, bc_config)
variables = with_norm_stats(bc.init(jax.random.key(0), bc_config), norm_stats)
loss_fn = functools.partial(bc.loss, config=bc_config)   # (variables, batch, rng, train) -> (loss, metrics)
result = fit(config, loss_fn, variables, train_loader, val_data=val_loader, run_dir="runs/bc",
             norm_stats=norm_stats, model_type="bc", model_config=bc_config)
result.best_variables()                               # restored from the best checkpoint (by val MAE)
```

- ``TrainState`` holds ``params`` (trained, float32 master copy), ``constants`` (frozen variable collections such
  as FrozenBatchNorm buffers and the normalisation statistics: never updated, never decayed), ``opt_state``,
  ``step`` and ``rng``.
- ``make_optimizer``: LeRobot's preset: ``clip_by_global_norm`` (torch's rule, ``min(1, c / (norm + 1e-6))``)
  then AdamW (decoupled weight decay, applied to every parameter as torch's AdamW does) with a separate learning
  rate for parameters under a module whose name starts with ``backbone``; ``optimizer="adam"`` gives
  torch's Adam (L2 weight decay added to the gradient) for the study's BC.
- ``make_train_step``: ``jax.jit`` once with ``donate_argnums=0``, the state replicated and the batch split on the
  ``"data"`` axis of a ``Mesh`` over all devices (``NamedSharding``; docs/multi_gpu.md for several hosts). ``compute_dtype="bfloat16"`` casts
  params and constants (not the normalisation statistics) to bfloat16 for the forward/backward pass (models
  compute in their params' dtype); gradients and the optimizer update stay float32.
- ``fit``: early stopping on ``val_mae`` with patience, orbax checkpoints (``jaxact.models.checkpoint``) with
  exact resume, ``metrics.jsonl``, optional Weights & Biases / TensorBoard, a tqdm bar with ETA and
  ``loss.png``.

A loss function is ``loss_fn(variables, batch, rng, train) -> (loss, metrics)``: ``variables`` is
``{"params": ..., **constants}``, ``batch`` a dict of arrays in raw units (uint8 images), ``metrics`` a dict of
scalars that should include ``mae`` (raw units) for early stopping.
"""


from jaxact.models.train.args import (add_train_arguments, resume_from_args, split_from_args,
                                     train_config_from_args)
from jaxact.models.train.config import REPORTERS, TrainConfig, TrainConfigError
from jaxact.models.train.data import dataset_loaders
from jaxact.models.train.loop import CHECKPOINT_DIR, FitResult, TrainingDivergedError, fit
from jaxact.models.train.metrics import METRICS_FILE, PLOT_FILE, plot_metrics, read_metrics
from jaxact.models.train.optimizer import backbone_labels, clip_by_global_norm_torch, global_norm, make_optimizer
from jaxact.models.train.step import (DATA_AXIS, TrainState, TrainStep, create_train_state, evaluate,
                                      make_eval_step, make_mesh, make_train_step)

__all__ = [
    "TrainConfig",
    "TrainConfigError",
    "TrainState",
    "TrainStep",
    "create_train_state",
    "make_optimizer",
    "backbone_labels",
    "clip_by_global_norm_torch",
    "global_norm",
    "make_mesh",
    "make_train_step",
    "make_eval_step",
    "evaluate",
    "fit",
    "FitResult",
    "TrainingDivergedError",
    "plot_metrics",
    "read_metrics",
    "dataset_loaders",
    "add_train_arguments",
    "train_config_from_args",
    "resume_from_args",
    "split_from_args",
    "CHECKPOINT_DIR",
    "DATA_AXIS",
    "METRICS_FILE",
    "PLOT_FILE",
    "REPORTERS",
]


def __getattr__(name: str):
    # The loader fakes moved to jaxact.testing; code that imported them from here keeps working.
    if name in ("BatchSpec", "FakeLoader"):
        import jaxact.testing

        return getattr(jaxact.testing, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
