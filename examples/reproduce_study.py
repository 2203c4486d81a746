"""Reproduce the SO-101 study in the MJX sim: 50 teleoperation-paced demonstrations, ACT at LeRobot's defaults and
the study's BC, batched evaluation under every condition, the study's Table I, figures and a results page.

    python examples/reproduce_study.py --out runs/study --time-budget-s 480        # rerun until it says "done"
    python examples/reproduce_study.py collect train-act --out runs/study          # single stages
    python examples/reproduce_study.py eval report --out runs/study --write-docs docs/results.md
    python examples/reproduce_study.py data-efficiency report --out runs/study --time-budget-s 480
    python examples/reproduce_study.py --smoke --out /tmp/study_smoke              # tiny sizes, a 2-core CPU

Stages (default: collect train eval report), each resuming from what the run folder already holds:

1. collect: 50 demonstrations of the study-paced expert (``ExpertConfig.teleop()``: ~337 steps at 10 Hz) in
   ``EnvConfig.study()`` (cube and bowl positions and the light drawn per episode; 240x320 cameras), written as a
   LeRobotDataset v3.0 in ``dataset/``; the episodes are split 40 / 5 / 5 (train / validation / test, seeded).
2. train (``train-NAME`` for one policy): every policy of ``--policies`` (default ``act bc``) from its recipe
   (``RECIPES``): ACT with LeRobot 0.6.1's defaults (chunk 100, AdamW 1e-5, batch 8, 100k updates; the final
   checkpoint is evaluated, as LeRobot's); the study's BC (two ResNet-18 encoders at 224x224, MLP 1030 -> 512 ->
   256 -> 6, dropout 0.1, MSE, Adam 1e-5, batch 32, clip 10, at most 30k updates, early stopping on validation MAE
   with patience 5, the best checkpoint evaluated, EMA 0.5 at inference). With ``--time-budget-s`` a training stops
   at the budget with a checkpoint of its last step (and keeps its best); the next call resumes it exactly.
3. eval (``eval-NAME``): each trained policy with ``jaxact.sim.evaluate`` on 200 episodes of every condition
   (in_distribution, position_shift, lighting, distractors, camera_shift), the same episodes for every policy
   (seed 1; the demonstrations used seed 0); a condition already evaluated for the same checkpoint is kept.
4. report: ``results.json`` (every number), ``results.md`` (the Table-I-style pick / place / full table per policy
   and condition with Wilson 95% intervals), ``figures/`` (ACT losses, BC curves, predicted vs demonstrated actions
   and per-joint errors on the validation episodes, success by condition, data efficiency); ``--write-docs PAGE``
   also rewrites PAGE's "## Study reproduction" section from results.json (figures and a few rollout videos copied
   beside it into ``study/``).
5. data-efficiency: the same recipes trained on 10, 25, 50 and 100 demonstrations (a 100-episode dataset of the
   same expert; 80 / 10 / 10 % of each count) and evaluated in distribution; a table and a PNG in the report.

Backbones start from torchvision's ImageNet ResNet-18 as LeRobot's and the study's did (``--backbone-weights
imagenet``, the default: downloaded once into ``$JAXACT_CACHE`` or ``~/.cache/jaxact/weights``, SHA-256 checked; or
a path or URL). Where that file cannot be had, training starts from random init and every output says so
(``--strict-weights`` makes that an error). Add a variant (e.g. the policy that beats the study) as one more
``PolicyRecipe`` in ``RECIPES`` and name it in ``--policies``.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

RESULTS_FILE = "results.json"
STUDY_FILE = "study.json"
TRAIN_STATUS = "study_train.json"
EVAL_STATUS = "study_eval.json"
DOCS_SECTION = "Study reproduction"
STAGES = ("collect", "train", "eval", "report", "data-efficiency")
DEFAULT_STAGES = ("collect", "train", "eval", "report")
SUBTASKS = ("pick", "place", "full")
# Table I of the study (the real SO-101, its own trials): success rates of its ACT and BC.
STUDY_REPORTED = {"act": {"pick": 0.70, "place": 0.60, "full": 0.60}, "bc": {"pick": 0.0, "place": 0.0, "full": 0.0}}


class StudyError(ValueError):
    """A run folder, a setting or a stage that cannot go on; the message says which and what to do."""


# ------------------------------------------------------------------------------------------------ settings
def _study_env():
    from jaxact.sim import EnvConfig

    return EnvConfig.study()


def _teleop_expert():
    from jaxact.sim.expert import ExpertConfig

    return ExpertConfig.teleop()


@dataclasses.dataclass(frozen=True)
class StudyConfig:
    """The sizes of one reproduction (``study()``: the study's; ``smoke()``: a CPU check of the whole script).

    episodes / split: demonstrations and their (train, val, test) episode counts; seed: demonstrations, split
    and training order. env / expert / idle_tail_s / collect_batch_size / video_codec: how they are collected
    (``jaxact.sim.collect``). eval_episodes / eval_batch_size / eval_seed / conditions / videos: the evaluation
    (``jaxact.sim.evaluate``; videos: the first episodes of each condition written as mp4). trajectory_episodes:
    validation episodes drawn in the trajectory figures. de_counts / de_conditions / de_eval_episodes: the
    data-efficiency curve. is_smoke: made by ``smoke()``.
    """

    episodes: int = 50
    split: tuple[int, int, int] = (40, 5, 5)
    seed: int = 0
    env: Any = dataclasses.field(default_factory=_study_env)
    expert: Any = dataclasses.field(default_factory=_teleop_expert)
    idle_tail_s: float | None = 1.0
    collect_batch_size: int = 32  # every world's frames are kept for writing: 32 x 501 x 2 x 240x320x3 = 7.4 GB
    video_codec: str = "libsvtav1"
    eval_episodes: int = 200
    eval_batch_size: int = 200
    eval_seed: int = 1
    conditions: tuple[str, ...] = ("in_distribution", "position_shift", "lighting", "distractors", "camera_shift")
    videos: int = 3
    trajectory_episodes: int = 5
    de_counts: tuple[int, ...] = (10, 25, 50, 100)
    de_conditions: tuple[str, ...] = ("in_distribution",)
    de_eval_episodes: int = 200
    is_smoke: bool = False

    def __post_init__(self):
        from jaxact.sim import CONDITIONS

        for name in ("split", "conditions", "de_counts", "de_conditions"):
            object.__setattr__(self, name, tuple(getattr(self, name)))
        if len(self.split) != 3 or sum(self.split) != self.episodes or min(self.split) < 0 or self.split[0] < 1:
            raise StudyError(f"StudyConfig.split {self.split} must be 3 counts summing to episodes={self.episodes} "
                             f"with at least one training episode")
        for name in ("episodes", "collect_batch_size", "eval_episodes", "eval_batch_size", "de_eval_episodes"):
            if getattr(self, name) < 1:
                raise StudyError(f"StudyConfig.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("conditions", "de_conditions"):
            unknown = [c for c in getattr(self, name) if c not in CONDITIONS]
            if unknown or not getattr(self, name):
                raise StudyError(f"StudyConfig.{name} {getattr(self, name)}: expected some of {CONDITIONS}")
        if not self.de_counts or min(self.de_counts) < 2:
            raise StudyError(f"StudyConfig.de_counts {self.de_counts}: each count needs >= 2 demonstrations "
                             f"(one to train on, one to validate on)")

    @classmethod
    def study(cls, **changes) -> "StudyConfig":
        return cls(**changes)

    @classmethod
    def smoke(cls, **changes) -> "StudyConfig":
        """Tiny sizes that run every stage on a 2-core CPU: 3 short scripted demonstrations at 24x32."""
        from jaxact.sim import EnvConfig
        from jaxact.sim.expert import ExpertConfig

        base = dict(episodes=3, split=(1, 1, 1), env=EnvConfig(episode_steps=80, top_size_hw=(24, 32),
                                                               wrist_size_hw=(24, 32)),
                    expert=ExpertConfig.scripted(), idle_tail_s=None, collect_batch_size=3, video_codec="h264",
                    eval_episodes=2, eval_batch_size=2, conditions=("in_distribution",), videos=2,
                    trajectory_episodes=1, de_counts=(2, 3), de_eval_episodes=2, is_smoke=True)
        base.update(changes)
        return cls(**base)

    def dataset_fields(self) -> dict[str, Any]:
        """The settings the collected dataset depends on (a run folder keeps them for good)."""
        return _jsonable({k: getattr(self, k) for k in ("episodes", "seed", "env", "expert", "idle_tail_s", "is_smoke")})

    def to_dict(self) -> dict[str, Any]:
        return _jsonable(dataclasses.asdict(self))


@dataclasses.dataclass(frozen=True)
class PolicyRecipe:
    """How one policy of the study is trained and run.

    model_type: "act" or "bc" (``jaxact.models.pipeline.train_policy``); model / train: fields of its model config
    and of ``TrainConfig`` over the preset (``TrainConfig.act_study()`` / ``bc_study()``); select: which checkpoint
    is evaluated, "best" (by validation MAE) or "last"; execution: ``Execution`` fields that replace the trained
    policy's at evaluation (None: keep them); image_size: frames resized to (H, W) for training (None: the
    cameras' size); trained_as: evaluate another recipe's trained policy instead of training one (an
    execution-only variant); smoke_model / smoke_train: what ``--smoke`` changes on top.
    """

    name: str
    label: str
    model_type: str
    model: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    train: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    select: str = "best"
    execution: Mapping[str, Any] | None = None
    image_size: tuple[int, int] | None = None
    trained_as: str | None = None
    smoke_model: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    smoke_train: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    description: str = ""

    def __post_init__(self):
        if self.model_type not in ("act", "bc"):
            raise StudyError(f"recipe {self.name}: model_type {self.model_type!r}; expected 'act' or 'bc'")
        if self.select not in ("best", "last"):
            raise StudyError(f"recipe {self.name}: select {self.select!r}; expected 'best' or 'last'")

    @property
    def training_name(self) -> str:
        """The recipe whose training run this policy uses (itself unless ``trained_as``)."""
        return self.trained_as or self.name

    def model_overrides(self, smoke: bool) -> dict[str, Any]:
        return {**self.model, **(self.smoke_model if smoke else {})}

    def train_config(self, smoke: bool):
        from jaxact.models.train import TrainConfig

        preset = TrainConfig.act_study if self.model_type == "act" else TrainConfig.bc_study
        return preset(**{**self.train, **(self.smoke_train if smoke else {})})

    def uses_resnet18(self, smoke: bool) -> bool:
        """Whether its backbone is a ResNet-18 (the pretrained weights apply)."""
        return self.model_overrides(smoke).get("backbone", "resnet18") == "resnet18"

    def to_dict(self, smoke: bool) -> dict[str, Any]:
        return _jsonable({"name": self.name, "label": self.label, "model_type": self.model_type,
                          "model_overrides": self.model_overrides(smoke),
                          "train_config": self.train_config(smoke).to_dict(), "select": self.select,
                          "execution": self.execution, "image_size": self.image_size, "trained_as": self.trained_as,
                          "description": self.description})


def _config_changes(config, base) -> dict[str, Any]:
    """The fields of a dataclass instance that differ from ``base`` (a library preset as overrides)."""
    return {f.name: getattr(config, f.name) for f in dataclasses.fields(config)
            if getattr(config, f.name) != getattr(base, f.name)}


def _bc_chunked_overrides() -> dict[str, Any]:
    from jaxact.models.bc import BCConfig

    return _config_changes(BCConfig.chunked(), BCConfig())


_ACT_SMOKE = dict(chunk_size=5, n_action_steps=5, dim_model=32, n_heads=2, dim_feedforward=64, n_encoder_layers=1,
                  n_decoder_layers=1, n_vae_encoder_layers=1, latent_dim=4)
_BC_SMOKE = dict(backbone="tiny", image_size=(32, 32), hidden_dims=(32, 16))
_SMOKE_TRAIN = dict(steps=4, batch_size=2, log_every=1, eval_every=2, save_every=2)
# Validation and a checkpoint every 5k updates (LeRobot validates never and saves every 20k): a killed call loses
# at most 5k updates, and the losses figure has a validation curve.
_ACT_TRAIN = dict(eval_every=5_000, save_every=5_000)
_BC_TRAIN = dict(steps=30_000, early_stopping_patience=5)

RECIPES: dict[str, PolicyRecipe] = {recipe.name: recipe for recipe in (
    PolicyRecipe("act", "ACT (LeRobot defaults)", "act", train=_ACT_TRAIN, select="last",
                 smoke_model=_ACT_SMOKE, smoke_train=_SMOKE_TRAIN,
                 description="LeRobot 0.6.1's ACTConfig and optimiser preset; the final checkpoint, as LeRobot's"),
    PolicyRecipe("bc", "BC (the study's)", "bc", train=_BC_TRAIN, select="best",
                 smoke_model=_BC_SMOKE, smoke_train=_SMOKE_TRAIN,
                 description="two ResNet-18 encoders, 224x224, MLP 1030-512-256-6, dropout 0.1, MSE, Adam 1e-5, "
                             "batch 32, clip 10, <= 30k updates, early stopping on val MAE (patience 5), EMA 0.5"),
    PolicyRecipe("act_te", "ACT + temporal ensembling", "act", trained_as="act", select="last",
                 execution={"n_action_steps": 1, "temporal_ensemble_coeff": 0.01},
                 description="the act run, predicting every step with ACT's temporal ensembling (coefficient 0.01)"),
    PolicyRecipe("bc_chunked", "BC, chunked (100)", "bc", model=_bc_chunked_overrides(), train=_BC_TRAIN,
                 select="best", smoke_model={**_BC_SMOKE, "chunk_size": 5, "n_action_steps": 5},
                 smoke_train=_SMOKE_TRAIN,
                 description="the study's BC head predicting 100 actions, executed as a queue (BCConfig.chunked())"),
)}


# ---------------------------------------------------------------------------------------------- small helpers
def _jsonable(value):
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return _jsonable(dataclasses.asdict(value))
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    return value


def write_json(path: Path, data: Any) -> Path:
    """Write JSON atomically (a temporary file beside it, then a rename)."""
    from jaxact import files

    return files.atomic_write_text(path, json.dumps(_jsonable(data), indent=2) + "\n")


def read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise StudyError(f"{path}: not valid JSON ({err}); it is this script's record, delete it to redo its "
                         f"stage") from err


class Budget:
    """Wall time left to this call: ``total_s`` from ``start`` (None: no limit); ``clock`` is injectable.

    reserve_s: kept for saving and writing results. after_training_s: also left by a training for what follows it
    in the same call (its evaluation), so that one call can train, evaluate and write results.
    """

    def __init__(self, total_s: float | None, *, reserve_s: float = 45.0, after_training_s: float = 0.0,
                 clock: Callable[[], float] = time.monotonic, start: float | None = None):
        if after_training_s < 0:
            raise StudyError(f"--leave-after-training-s: expected seconds >= 0, got {after_training_s}")
        self.total_s, self.reserve_s, self.clock = total_s, float(reserve_s), clock
        self.after_training_s = float(after_training_s)
        self.start = clock() if start is None else start

    def left_s(self) -> float:
        return float("inf") if self.total_s is None else self.total_s - (self.clock() - self.start)

    def allows(self, needed_s: float) -> bool:
        """Whether ``needed_s`` more seconds fit before the reserve kept for writing results."""
        return self.left_s() - self.reserve_s >= needed_s

    def training_should_stop(self, step: int) -> bool:
        """``fit``'s ``should_stop``: stop when only the reserve and ``after_training_s`` are left."""
        return self.left_s() <= self.reserve_s + self.after_training_s


def demo_split(count: int) -> tuple[int, int]:
    """(train, val) episodes of ``count`` demonstrations, the study's 40 / 5 / 5 per 50: train round(0.8 n),
    val max(1, round(0.1 n)), the rest held out."""
    if count < 2:
        raise StudyError(f"demo_split: {count} demonstration(s); at least 2 are needed (train and val)")
    val = max(1, int(0.1 * count + 0.5))
    train = min(int(0.8 * count + 0.5), count - val)
    return train, val


# -------------------------------------------------------------------------------------------------- the run
@dataclasses.dataclass
class Study:
    """One call of the script on one run folder."""

    out_dir: Path
    config: StudyConfig
    policies: tuple[str, ...]
    budget: Budget
    backbone_spec: str | None
    strict_weights: bool = False
    allow_partial: bool = False
    progress: bool = True
    min_train_start_s: float = 120.0
    eval_estimate_s: float = 120.0
    recipes: Mapping[str, PolicyRecipe] = dataclasses.field(default_factory=lambda: dict(RECIPES))
    _backbone: dict | None = None
    messages: list[str] = dataclasses.field(default_factory=list)

    def say(self, message: str) -> None:
        self.messages.append(message)
        if self.progress:
            print(f"[study] {message}", flush=True)

    def recipe(self, name: str) -> PolicyRecipe:
        if name not in self.recipes:
            raise StudyError(f"unknown policy {name!r}; the recipes are {sorted(self.recipes)}")
        return self.recipes[name]

    # ---- folders
    @property
    def dataset_dir(self) -> Path:
        return self.out_dir / "dataset"

    def train_dir(self, name: str, prefix: str = "") -> Path:
        return self.out_dir / prefix / "train" / name

    def eval_dir(self, name: str, condition: str, prefix: str = "") -> Path:
        return self.out_dir / prefix / "eval" / name / condition

    # ---- the run folder's own record
    def open_folder(self, argv: Sequence[str]) -> None:
        """Create or check ``study.json`` (a folder keeps the dataset settings it was made with) and log this call."""
        path = self.out_dir / STUDY_FILE
        call = {"argv": list(argv), "started": _now(), **device_info(), "code": code_version()}
        if path.exists():
            record = read_json(path)
            saved, current = record.get("dataset_settings"), self.config.dataset_fields()
            if saved != current:
                changed = sorted(k for k in set(saved or {}) | set(current) if (saved or {}).get(k) != current.get(k))
                made = "with --smoke" if (saved or {}).get("is_smoke") else "without --smoke"
                raise StudyError(f"{path}: this run folder was made {made} and other dataset settings ({changed} "
                                 f"differ); use another --out or the same settings")
        else:
            if self.out_dir.exists() and any(self.out_dir.iterdir()):
                raise StudyError(f"{self.out_dir}: not empty and holds no {STUDY_FILE}; refusing to write a study "
                                 f"run into it (choose a new or empty --out)")
            record = {"what": "jaxact study reproduction run folder", "dataset_settings": self.config.dataset_fields(),
                      "calls": []}
        record["config"] = self.config.to_dict()
        record["calls"].append(call)
        write_json(path, record)

    # ---- backbone weights
    def backbone(self) -> dict:
        """What the ResNet-18 backbones start from in this call: ``{"requested", "path", "init", "note"}``."""
        if self._backbone is None:
            from jaxact.models.weights import WeightsError, resolve_backbone_weights

            spec = self.backbone_spec
            record = {"requested": spec, "path": None, "init": "random", "note": None}
            try:
                path = resolve_backbone_weights(spec, progress=self.progress)
            except WeightsError as err:
                if self.strict_weights:
                    raise
                record["note"] = f"the {spec} weights could not be had ({err}); the backbones start from random init"
                self.say(f"WARNING: {record['note']}")
            else:
                if path is not None:
                    from jaxact.models.weights import sha256_of

                    record.update(path=str(path), init="pretrained", sha256=sha256_of(path))
            self._backbone = record
        return self._backbone

    # ---- stage 1: collect
    def collect(self, root: Path | None = None, episodes: int | None = None) -> dict:
        """The demonstrations (``dataset/``), collected once; returns the collection summary."""
        from jaxact.sim import collect
        from jaxact.sim.expert import ScriptedExpert

        root = root or self.dataset_dir
        episodes = episodes or self.config.episodes
        summary_path = root.with_name(root.name + ".collect.json")
        if summary_path.exists() and (root / "meta" / "info.json").exists():
            summary = read_json(summary_path)
            if summary.get("episodes") != episodes:
                raise StudyError(f"{summary_path}: {summary.get('episodes')} demonstrations collected, {episodes} "
                                 f"asked for; use another --out")
            self.say(f"collect: {root} holds its {episodes} demonstrations")
            return summary
        partial = root.with_name(root.name + ".partial")
        if partial.exists():
            self.say(f"collect: removing {partial}, left by a collection that did not finish")
            shutil.rmtree(partial)
        if root.exists():
            raise StudyError(f"{root} exists but {summary_path.name} does not: it was not written by this script's "
                             f"collect stage; move it away to collect again")
        config = self.config
        self.say(f"collect: {episodes} demonstrations ({'scripted' if config.is_smoke else 'teleoperation-paced'} "
                 f"expert, {config.env.episode_steps} steps at most, cameras {config.env.top_size_hw})")
        start = time.perf_counter()
        expert = ScriptedExpert(control_hz=config.env.control_hz, config=config.expert)
        summary = collect(episodes, partial, seed=config.seed, batch_size=config.collect_batch_size,
                          env_config=config.env, expert=expert, video_codec=config.video_codec,
                          idle_tail_s=config.idle_tail_s, verbose=self.progress)
        os.replace(partial, root)
        summary.update(root=str(root), wall_s=time.perf_counter() - start, device=device_info())
        write_json(summary_path, summary)
        return summary

    # ---- stage 2: train
    def train(self, name: str, *, dataset: Path | None = None, split: tuple[int, ...] | None = None,
              prefix: str = "") -> dict:
        """Train (or resume) one recipe's run; returns its status (``complete`` once it reached its end)."""
        from jaxact.models.pipeline import train_policy

        recipe = self.recipe(name)
        if recipe.trained_as:
            raise StudyError(f"policy {name} is evaluated from the {recipe.trained_as} run; train that one")
        run_dir = self.train_dir(name, prefix)
        label = f"{prefix}/{name}" if prefix else name
        status_path = run_dir / TRAIN_STATUS
        status = read_json(status_path) if status_path.exists() else {"calls": []}
        if status.get("complete"):
            self.say(f"train {label}: done ({status['step']} steps)")
            return status
        if not self.budget.allows(self.min_train_start_s + self.budget.after_training_s):
            self.say(f"train {label}: {self.budget.left_s():.0f} s left, not enough to start; rerun to go on")
            return status
        smoke = self.config.is_smoke
        train_config = recipe.train_config(smoke)
        backbone = status.get("backbone")
        if backbone is None:  # fixed at the run's first call: a resumed run keeps what it started from
            backbone = self.backbone() if recipe.uses_resnet18(smoke) else {
                "requested": None, "path": None, "init": "random", "note": "this backbone is not a ResNet-18"}
        weights_path = backbone.get("path")
        if weights_path and not Path(weights_path).is_file():
            raise StudyError(f"{status_path}: the run started from {weights_path}, which is gone; put it back "
                             f"(--backbone-weights {backbone.get('requested')} fetches it again) or start a new --out")
        dataset = dataset or self.dataset_dir
        split = split or self.config.split
        started, first_step = time.perf_counter(), status.get("step", 0)
        self.say(f"train {label}: {recipe.label}, up to {train_config.steps} steps from step {first_step} "
                 f"({'ImageNet' if backbone['init'] == 'pretrained' else 'random'} backbone init)")
        status.update(recipe=recipe.to_dict(smoke), backbone=backbone, split=list(split), dataset=str(dataset),
                      complete=False, steps=train_config.steps)
        write_json(status_path, status)  # the backbone is fixed before the first checkpoint exists
        frame_cache = self._frame_cache(dataset, run_dir)
        try:
            trained = train_policy(dataset, run_dir, model_type=recipe.model_type,
                                   model_overrides=recipe.model_overrides(smoke), train_config=train_config,
                                   split=tuple(split), split_seed=self.config.seed, image_size=recipe.image_size,
                                   backbone_weights=weights_path, resume=True, progress=self.progress,
                                   cache_dir=frame_cache, should_stop=self.budget.training_should_stop)
        finally:
            if frame_cache is not None:
                shutil.rmtree(frame_cache, ignore_errors=True)
        fit = trained.fit
        complete = bool(fit.stopped_early or fit.step >= train_config.steps)
        status.update(complete=complete, step=fit.step, steps=train_config.steps, stopped_early=fit.stopped_early,
                      best_step=fit.best_step, best_val_mae=fit.best_val_mae, run_dir=str(run_dir),
                      split_episodes={k: v.tolist() for k, v in trained.split.items()})
        status["calls"].append({"started": _now(), "from_step": first_step, "to_step": fit.step,
                                "wall_s": time.perf_counter() - started, **device_info()})
        write_json(status_path, status)
        self.say(f"train {label}: step {fit.step}/{train_config.steps}"
                 + (" (early stop)" if fit.stopped_early else "") + ("" if complete else "; rerun to go on"))
        return status

    def _frame_cache(self, dataset: Path, run_dir: Path) -> str | None:
        """A memory-mapped frame cache on disk when the decoded frames would not fit the loader's RAM budget
        (``dataset_loaders``' default ``cache_budget_mb``, 8192 MiB: the 50 study demonstrations fit, 100 do not)."""
        from jaxact.data import open_dataset

        ds = open_dataset(dataset)
        frame_bytes = sum(int(np.prod(ds.features[key]["shape"])) for key in ds.camera_keys)
        if ds.num_frames * frame_bytes <= 8192 * 2**20:
            return None
        return str(run_dir / "frame_cache")  # this call's decoded frames, removed after its training

    def training_status(self, name: str, prefix: str = "") -> dict | None:
        path = self.train_dir(self.recipe(name).training_name, prefix) / TRAIN_STATUS
        return read_json(path) if path.exists() else None

    # ---- stage 3: evaluate
    def load(self, name: str, prefix: str = ""):
        """(policy, training status) of a recipe: its selected checkpoint with the recipe's execution."""
        from jaxact.models.pipeline import load_policy, policy_from_checkpoint
        from jaxact.models.policy import Execution

        recipe = self.recipe(name)
        status = self.training_status(name, prefix)
        run_dir = self.train_dir(recipe.training_name, prefix)
        if recipe.select == "last":
            policy = policy_from_checkpoint(run_dir, step=status["step"])
        else:
            policy = load_policy(run_dir)
        if recipe.execution is not None:
            policy = policy.with_execution(Execution(**recipe.execution))
        return policy, status

    def evaluate(self, name: str, conditions: Sequence[str] | None = None, *, prefix: str = "",
                 episodes: int | None = None) -> dict[str, dict]:
        """Evaluate one policy on each condition not yet evaluated for its current checkpoint."""
        from jaxact.cli import env_config_for_policy
        from jaxact.sim import evaluate

        conditions = tuple(conditions or self.config.conditions)
        episodes = episodes or self.config.eval_episodes
        status = self.training_status(name, prefix)
        label = f"{prefix}/{name}" if prefix else name
        if status is None or "step" not in status:
            self.say(f"eval {label}: not trained yet")
            return {}
        if not status.get("complete") and not self.allow_partial:
            self.say(f"eval {label}: training is at step {status['step']}/{status['steps']}; evaluating after it "
                     f"ends (or pass --allow-partial)")
            return {}
        done, todo = {}, []
        for condition in conditions:
            path = self.eval_dir(name, condition, prefix) / EVAL_STATUS
            record = read_json(path) if path.exists() else None
            if (record and record["training_step"] == status["step"] and record["episodes"] == episodes
                    and record["seed"] == self.config.eval_seed):
                done[condition] = record
            else:
                todo.append(condition)
        if not todo:
            self.say(f"eval {label}: every condition evaluated")
            return done
        policy = None
        for condition in todo:
            estimate = max([r["wall_s"] for r in done.values()] + [self.eval_estimate_s])
            if not self.budget.allows(estimate):
                self.say(f"eval {label}: {self.budget.left_s():.0f} s left, {condition} needs about {estimate:.0f} s; "
                         f"rerun to go on")
                break
            if policy is None:
                policy, _ = self.load(name, prefix)
                env = env_config_for_policy(policy, base=self.config.env)
            out_dir = self.eval_dir(name, condition, prefix)
            if out_dir.exists():
                shutil.rmtree(out_dir)  # an older checkpoint's or an unfinished evaluation's files
            start = time.perf_counter()
            result = evaluate(policy, condition=condition, num_episodes=episodes, seed=self.config.eval_seed,
                              batch_size=min(self.config.eval_batch_size, episodes), env_config=env,
                              out_dir=out_dir, num_videos=self.config.videos, verbose=self.progress)
            record = {"policy": name, "condition": condition, "training_step": status["step"], "episodes": episodes,
                      "seed": self.config.eval_seed, "wall_s": time.perf_counter() - start,
                      **{s: _rate(result[s]) for s in SUBTASKS}, "summary": result["summary"],
                      "videos": [os.path.relpath(p, self.out_dir) for p in result.video_paths],
                      "env_config": env, **device_info()}
            write_json(out_dir / EVAL_STATUS, record)
            done[condition] = read_json(out_dir / EVAL_STATUS)
            self.say(f"eval {label} [{condition}]: pick {_pct(record['pick'])}, place {_pct(record['place'])}, "
                     f"full {_pct(record['full'])} of {episodes}")
        return done

    # ---- stage 5: data efficiency
    def data_efficiency(self) -> None:
        """Collect the largest count once, then train and evaluate every (policy, count) not done yet."""
        counts = sorted(self.config.de_counts)
        root = self.out_dir / "data_efficiency" / "dataset"
        self.collect(root, counts[-1])
        for name in self.trained_policies():
            for count in counts:
                train, val = demo_split(count)
                prefix = f"data_efficiency/n{count}"
                self.train(name, dataset=root, split=(train, val, counts[-1] - train - val), prefix=prefix)
        for name in self.policies:
            for count in counts:
                self.evaluate(name, self.config.de_conditions, prefix=f"data_efficiency/n{count}",
                              episodes=self.config.de_eval_episodes)

    def trained_policies(self) -> list[str]:
        """The training runs ``--policies`` needs, in order (an execution-only variant needs its base run)."""
        return list(dict.fromkeys(self.recipe(name).training_name for name in self.policies))


def _rate(entry: Mapping[str, Any]) -> dict[str, Any]:
    return {"rate": float(entry["rate"]), "ci95": [float(v) for v in entry["ci95"]],
            "successes": int(entry["successes"]), "episodes": int(entry["episodes"])}


def _pct(rate: Mapping[str, Any]) -> str:
    return f"{100 * rate['rate']:.1f}%"


def _now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")


def device_info() -> dict[str, Any]:
    """The accelerator this call runs on: jax's first device's kind (the card), platform and device count."""
    import jax

    device = jax.devices()[0]
    return {"device": getattr(device, "device_kind", str(device)), "platform": device.platform,
            "num_devices": jax.device_count()}


def code_version() -> dict[str, Any]:
    """The git commit of this checkout (None outside a git checkout), Python's and the libraries' versions."""
    from importlib import metadata

    root = Path(__file__).resolve().parents[1]
    try:
        commit = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True,
                                text=True, timeout=10, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        commit = None
    versions = {}
    for name in ("jax", "jaxlib", "flax", "optax", "mujoco", "mujoco-mjx"):
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    return {"commit": commit, "python": platform.python_version(), **versions}


# --------------------------------------------------------------------------------------- trajectories (report)
def validation_trajectories(policy, dataset_root: str | os.PathLike, episodes: Sequence[int], *,
                            image_size: tuple[int, int] | None = None, batch_size: int = 64
                            ) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """``{episode: (predicted (T, A), demonstrated (T, A))}``: the policy's first chunk action at every frame of
    each episode (the recorded observation in, no rollout), against the demonstrated action. Frames are decoded at
    ``image_size`` (None: the dataset's size, as training saw them); batches are padded to ``batch_size`` so the
    model compiles once."""
    from jaxact.data import open_dataset
    from jaxact.features import ACTION, OBS_STATE

    ds = open_dataset(dataset_root)
    out = {}
    for episode in episodes:
        columns = ds.episode_columns(int(episode))
        state, demonstrated = np.asarray(columns[OBS_STATE], np.float32), np.asarray(columns[ACTION], np.float32)
        frames = {key: np.stack(list(ds.iter_episode_frames(int(episode), key, size=image_size)))
                  for key in policy.spec.image_keys}
        predicted = []
        for start in range(0, state.shape[0], batch_size):
            stop = min(start + batch_size, state.shape[0])
            pad = batch_size - (stop - start)
            obs = {OBS_STATE: state[start:stop], **{k: v[start:stop] for k, v in frames.items()}}
            obs = {k: np.concatenate([v, np.repeat(v[-1:], pad, axis=0)]) if pad else v for k, v in obs.items()}
            predicted.append(np.asarray(policy.predict_chunk(obs))[:stop - start, 0])
        out[int(episode)] = (np.concatenate(predicted), demonstrated)
    return out


# ------------------------------------------------------------------------------------------------- the report
def collect_results(study: Study) -> dict[str, Any]:
    """Everything the run folder holds, as one JSON-able dict (what ``results.json`` stores)."""
    from jaxact.models.train import read_metrics

    out = study.out_dir
    record = read_json(out / STUDY_FILE)
    results: dict[str, Any] = {
        "what": "jaxact: the SO-101 study reproduced in the MJX sim" + (" (smoke sizes)" if study.config.is_smoke else ""),
        "config": record["config"], "calls": record["calls"],
        "study_reported": STUDY_REPORTED, "dataset": None, "policies": {}, "data_efficiency": {},
    }
    summary_path = study.dataset_dir.with_name("dataset.collect.json")
    if summary_path.exists():
        results["dataset"] = read_json(summary_path)
    names = [n for n in study.recipes  # the trained runs, and the variants evaluated from them
             if (study.train_dir(n) / TRAIN_STATUS).exists()
             or (study.recipes[n].trained_as and any(study.eval_dir(n, c).joinpath(EVAL_STATUS).exists()
                                                      for c in study.config.conditions))]
    for name in names:
        recipe = study.recipes[name]
        status = study.training_status(name)
        own = status.get("recipe") if not recipe.trained_as else None  # what the run was trained with
        entry = {"label": recipe.label, "recipe": own or recipe.to_dict(study.config.is_smoke), "training": status,
                 "evaluation": {}}
        metrics_path = study.train_dir(recipe.training_name) / "metrics.jsonl"
        if metrics_path.exists():
            records = read_metrics(metrics_path)
            train = [r for r in records if r.get("split") == "train"]
            val = [r for r in records if r.get("split") == "val"]
            entry["metrics"] = {"file": str(metrics_path.relative_to(out)), "first_train": train[0] if train else None,
                                "last_train": train[-1] if train else None, "last_val": val[-1] if val else None}
        for condition in study.config.conditions:
            path = study.eval_dir(name, condition) / EVAL_STATUS
            if path.exists():
                entry["evaluation"][condition] = read_json(path)
        results["policies"][name] = entry
    for name in study.recipes:
        by_count = {}
        for count in sorted(study.config.de_counts):
            prefix = f"data_efficiency/n{count}"
            status = study.training_status(name, prefix)
            if status is None:
                continue
            evaluation = {c: read_json(study.eval_dir(name, c, prefix) / EVAL_STATUS)
                          for c in study.config.de_conditions if (study.eval_dir(name, c, prefix) / EVAL_STATUS).exists()}
            by_count[str(count)] = {"split": status.get("split"), "training": status, "evaluation": evaluation}
        if by_count:
            results["data_efficiency"][name] = by_count
    return results


def _rates_table(results: Mapping[str, Any], conditions: Sequence[str]) -> dict[str, dict[str, dict]]:
    """{policy: {condition: {subtask: rate}}} of every evaluated (policy, condition), conditions in order."""
    rates = {}
    for name, entry in results["policies"].items():
        evaluation = entry["evaluation"]
        if any(c in evaluation for c in conditions):
            rates[name] = {c: {s: evaluation[c][s] for s in SUBTASKS} for c in conditions if c in evaluation}
    return rates


def write_report(study: Study, *, docs_page: Path | None = None, command: str | None = None,
                 bundle: Path | None = None) -> dict[str, Any]:
    """results.json, results.md and figures/ in the run folder (and the docs section with ``docs_page``, the
    ``write_bundle`` archive with ``bundle``)."""
    from jaxact.models.train import read_metrics
    from jaxact.report import (act_loss_figure, bc_curves_figure, data_efficiency_figure, joint_error_figure,
                               rate_table_markdown, success_figure, trajectory_figure)

    out = study.out_dir
    if docs_page is not None and not Path(docs_page).is_file():
        raise StudyError(f"{docs_page}: no such page; --write-docs rewrites a section of an existing markdown page")
    results = collect_results(study)
    figures_dir = out / "figures"
    figures: dict[str, str] = {}
    for name, entry in results["policies"].items():
        recipe = study.recipes[name]
        if recipe.trained_as:
            continue
        metrics = read_metrics(out / entry["metrics"]["file"]) if entry.get("metrics") else []
        if metrics:
            if recipe.model_type == "act":
                figures[f"{name}_losses"] = str(act_loss_figure(metrics, figures_dir / f"{name}_losses.png",
                                                                title=f"{recipe.label}: training losses"))
            else:
                figures[f"{name}_curves"] = str(bc_curves_figure(metrics, figures_dir / f"{name}_curves.png",
                                                                 title=f"{recipe.label}: MSE and MAE"))
        trajectories = _trajectories(study, name, entry["training"])
        if trajectories:
            fps = float(study.config.env.control_hz)
            figures[f"{name}_trajectories"] = str(trajectory_figure(
                trajectories, figures_dir / f"{name}_trajectories.png", fps=fps,
                title=f"{recipe.label}: predicted vs demonstrated actions, validation episodes"))
            figures[f"{name}_joint_error"] = str(joint_error_figure(
                trajectories, figures_dir / f"{name}_joint_error.png", fps=fps,
                title=f"{recipe.label}: per-joint absolute error, validation episodes"))
    labels = {name: entry["label"] for name, entry in results["policies"].items()}
    rates = _rates_table(results, study.config.conditions)
    table = rate_table_markdown(rates, labels=labels) if rates else None
    shared = [c for c in study.config.conditions if rates and all(c in r for r in rates.values())]
    if shared:  # the conditions every evaluated policy has
        figures["success"] = str(success_figure({labels[n]: {c: r[c] for c in shared} for n, r in rates.items()},
                                                figures_dir / "success_by_condition.png"))
    de_points = {}
    for name, by_count in results["data_efficiency"].items():
        condition = study.config.de_conditions[0]
        points = {int(c): v["evaluation"][condition]["full"] for c, v in by_count.items()
                  if condition in v["evaluation"]}
        if points:
            de_points[study.recipes[name].label] = points
    de_table = _data_efficiency_table(de_points) if de_points else None
    if de_points:
        figures["data_efficiency"] = str(data_efficiency_figure(de_points, figures_dir / "data_efficiency.png"))
    results.update(table=table, data_efficiency_table=de_table,
                   figures={k: str(Path(v).relative_to(out)) for k, v in figures.items()},
                   videos=_chosen_videos(results))
    write_json(out / RESULTS_FILE, results)
    section = results_section(results, command=command)
    (out / "results.md").write_text(section)
    if docs_page is not None:
        write_docs(results, out, Path(docs_page), command=command)
    if bundle is not None:
        path = write_bundle(out, Path(bundle), results)
        study.say(f"report: {path} ({path.stat().st_size / 2**20:.1f} MiB) holds the records, figures and chosen videos")
    study.say(f"report: {out / RESULTS_FILE}, {out / 'results.md'}, {len(figures)} figure(s) in {figures_dir}")
    return results


def _trajectories(study: Study, name: str, status: Mapping[str, Any]) -> dict | None:
    """Predicted vs demonstrated actions on the validation episodes, cached per checkpoint in figures/."""
    if not status or "step" not in status or not status.get("split_episodes", {}).get("val"):
        return None
    cache = study.out_dir / "figures" / f"{name}_trajectories.npz"
    if cache.exists():
        with np.load(cache) as saved:
            if int(saved["training_step"]) == int(status["step"]):
                return {int(e): (saved[f"predicted_{e}"], saved[f"demonstrated_{e}"]) for e in saved["episodes"]}
    if not (study.train_dir(name) / "checkpoints").is_dir() or not Path(status["dataset"]).is_dir():
        study.say(f"report: no checkpoints or dataset of {name} here (a bundle?); its trajectory figures are left out")
        return None
    policy, _ = study.load(name)
    episodes = status["split_episodes"]["val"][:study.config.trajectory_episodes]
    trajectories = validation_trajectories(policy, status["dataset"], episodes,
                                           image_size=study.recipe(name).image_size)
    cache.parent.mkdir(parents=True, exist_ok=True)
    np.savez(cache, training_step=status["step"], episodes=np.asarray(list(trajectories)),
             **{f"predicted_{e}": p for e, (p, _) in trajectories.items()},
             **{f"demonstrated_{e}": d for e, (_, d) in trajectories.items()})
    return trajectories


def _data_efficiency_table(points: Mapping[str, Mapping[int, Mapping[str, Any]]]) -> str:
    from jaxact.report import rate_cell

    counts = sorted({c for by_count in points.values() for c in by_count})
    lines = ["| policy | " + " | ".join(f"{c} demos" for c in counts) + " |", "|---|" + "---|" * len(counts)]
    for label, by_count in points.items():
        lines.append(f"| {label} | " + " | ".join(rate_cell(by_count[c]) if c in by_count else "-" for c in counts)
                     + " |")
    return "\n".join(lines)


def _chosen_videos(results: Mapping[str, Any], per_outcome: int = 2) -> dict[str, dict[str, list[str]]]:
    """Up to ``per_outcome`` successful and failed rollout videos per policy (in distribution first)."""
    chosen = {}
    for name, entry in results["policies"].items():
        picks = {"success": [], "failure": []}
        for condition, record in entry["evaluation"].items():
            for video in record.get("videos", []):
                kind = "success" if Path(video).stem.endswith("_full") else "failure"
                if len(picks[kind]) < per_outcome:
                    picks[kind].append(video)
        chosen[name] = picks
    return chosen


def results_section(results: Mapping[str, Any], *, command: str | None = None, assets: str | None = None) -> str:
    """The results page's "## Study reproduction" section, from ``results.json``'s contents. assets: the folder
    (relative to the page) holding the figures and videos; None links them as in the run folder."""
    config = results["config"]
    calls = results["calls"]
    codes = [c["code"] for c in calls if c.get("code")]
    commits = list(dict.fromkeys(str(c.get("commit") or "unknown (not a git checkout)") for c in codes))
    code = codes[-1] if codes else {}
    lines = [f"## {DOCS_SECTION}", ""]
    if results.get("what", "").endswith("(smoke sizes)"):
        lines += ["These are smoke sizes (`--smoke`): a check that every stage runs, not a result.", ""]
    work = [c for e in results["policies"].values() for c in e["training"].get("calls", [])]
    work += [r for e in results["policies"].values() for r in e["evaluation"].values()]
    devices = sorted({c["device"] for c in work if c.get("device")})  # the cards that trained and evaluated
    dates = [c["started"] for c in calls]
    if command is None:  # every distinct command of the run folder, with how often it ran
        counts = {}
        for call in calls:
            text = _command(call["argv"])
            counts[text] = counts.get(text, 0) + 1
        command = "; ".join(f"`{text}`" + (f" ({n} calls)" if n > 1 else "") for text, n in counts.items())
    else:
        command = f"`{command}`"
    init_notes = [f"{entry['label']}: {_backbone_text(entry['training']['backbone'])}"
                  for name, entry in results["policies"].items()
                  if entry["training"].get("backbone") and not entry["recipe"].get("trained_as")]
    dataset = results.get("dataset") or {}
    frames = dataset.get("frames")
    lines += [
        "| | |", "|---|---|",
        f"| command | {command or '-'} |",
        f"| card | {', '.join(devices) or '-'} |",
        f"| dates | {dates[0]} to {dates[-1]} ({_count(len(calls), 'call')}) |" if dates else "| dates | - |",
        f"| code | {', '.join(f'`{c}`' for c in commits) or '-'}; Python {code.get('python')}, jax {code.get('jax')}, "
        f"flax {code.get('flax')}, mujoco {code.get('mujoco')} |",
        f"| demonstrations | {config['episodes']} ({dataset.get('attempts', '?')} expert attempts), split "
        f"{'/'.join(map(str, config['split']))} (train/val/test), seed {config['seed']}"
        + (f", {frames} frames ({frames / config['episodes']:.0f} per episode)" if frames else "") + " |",
        f"| evaluation | {config['eval_episodes']} episodes per policy and condition, seed {config['eval_seed']} "
        f"(the same scenes for every policy) |",
        f"| backbone | {'; '.join(init_notes) or '-'} |",
        "",
    ]
    if results.get("table"):
        lines += ["Success in the sim (Wilson 95% intervals):", "", results["table"], ""]
    else:
        lines += ["No policy has been evaluated yet.", ""]
    reported = results.get("study_reported", {})
    if reported:
        lines += ["The study's own numbers (real SO-101, in distribution): "
                  + "; ".join(f"{name.upper()} pick {100 * r['pick']:.0f}% / place {100 * r['place']:.0f}% / full "
                              f"{100 * r['full']:.0f}%" for name, r in reported.items()) + ".", ""]
    for name, entry in results["policies"].items():
        training = entry["training"]
        if "step" not in training:
            continue
        state = "complete" if training.get("complete") else f"stopped at step {training['step']} of {training['steps']}"
        stop = " (early stopping)" if training.get("stopped_early") else ""
        mae = f", best validation MAE {training['best_val_mae']:.2f} at step {training['best_step']}" if (
            training.get("best_val_mae") is not None) else ""
        wall = sum(c.get("wall_s", 0) for c in training.get("calls", []))
        lines.append(f"- {entry['label']}: {training['step']} updates, {state}{stop}{mae}; "
                     f"{wall / 60:.1f} min of training over {_count(len(training.get('calls', [])), 'call')}.")
    lines.append("")

    def link(path: str) -> str:
        return f"{assets}/{Path(path).name}" if assets else path

    figures = results.get("figures", {})
    if figures:
        lines += ["Figures:", ""]
        lines += [f"![{key}]({link(path)})" for key, path in figures.items()]
        lines.append("")
    if results.get("data_efficiency_table"):
        lines += ["Full success against the number of demonstrations (in distribution):", "",
                  results["data_efficiency_table"], ""]
    videos = results.get("videos", {})
    if any(v["success"] or v["failure"] for v in videos.values()):
        lines += ["Rollout videos (top | wrist):", ""]
        for name, picks in videos.items():
            label = results["policies"][name]["label"]
            items = [f"[{kind} {i + 1}]({link(_video_asset_name(v) if assets else v)})"
                     for kind in ("success", "failure") for i, v in enumerate(picks[kind])]
            if items:
                lines.append(f"- {label}: " + ", ".join(items))
        lines.append("")
    lines += [f"Every number is in the run folder's `{RESULTS_FILE}`; rerun the command to resume or extend the run.",
              ""]
    return "\n".join(lines)


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}" + ("" if n == 1 else "s")


def _backbone_text(backbone: Mapping[str, Any]) -> str:
    """How a run's backbone started, for the page; a pretrained start that could not be had is flagged."""
    if backbone["init"] == "pretrained":
        return (f"ImageNet ResNet-18 (`{Path(backbone['path']).name}`, SHA-256 "
                f"`{str(backbone.get('sha256'))[:16]}…`)")
    if backbone.get("requested") in (None, "none", "random"):
        return "random init" + (f" ({backbone['note']})" if backbone.get("note") else " (`--backbone-weights none`)")
    return f"**random init**: {backbone.get('note')}"


def _video_asset_name(video: str) -> str:
    """eval/act/in_distribution/episode_000_full.mp4 -> act_in_distribution_episode_000_full.mp4."""
    parts = Path(video).parts
    return "_".join(parts[-3:]) if len(parts) >= 3 else Path(video).name


def write_docs(results: Mapping[str, Any], out_dir: Path, page: Path, *, command: str | None = None) -> Path:
    """Rewrite ``page``'s "## Study reproduction" section; figures and the chosen videos go to ``study/`` beside it."""
    from jaxact.report import replace_section

    if not page.is_file():
        raise StudyError(f"{page}: no such page; --write-docs rewrites a section of an existing markdown page")
    assets = page.parent / "study"
    assets.mkdir(parents=True, exist_ok=True)
    for path in results.get("figures", {}).values():
        shutil.copy2(out_dir / path, assets / Path(path).name)
    for picks in results.get("videos", {}).values():
        for video in picks["success"] + picks["failure"]:
            shutil.copy2(out_dir / video, assets / _video_asset_name(video))
    section = results_section(results, command=command, assets="study")
    text = replace_section(page.read_text(), DOCS_SECTION, section)
    from jaxact import files

    return files.atomic_write_text(page, text)


# The parts of a run folder a bundle leaves out: the data, the models and their caches.
_BUNDLE_SKIP_DIRS = {"dataset", "dataset.partial", "checkpoints", "policy", "policy.tmp", "policy.previous",
                     "frame_cache"}
_BUNDLE_SUFFIXES = {".json", ".jsonl", ".md", ".png", ".npz", ".csv"}


def write_bundle(out_dir: Path, bundle: Path, results: Mapping[str, Any]) -> Path:
    """A .tar.gz of the run folder's records, metrics, figures, trajectory caches and chosen videos (no dataset,
    checkpoints or exported policies): unpacked into a run folder elsewhere, ``report`` (and ``--write-docs``)
    runs there without the models."""
    import tarfile

    if not bundle.name.endswith(".tar.gz"):
        raise StudyError(f"{bundle}: a bundle is a .tar.gz file")
    videos = {v for picks in results.get("videos", {}).values() for v in picks["success"] + picks["failure"]}
    members = []
    for path in sorted(out_dir.rglob("*")):
        relative = path.relative_to(out_dir)
        if not path.is_file() or any(part in _BUNDLE_SKIP_DIRS for part in relative.parts[:-1]):
            continue
        if path.suffix in _BUNDLE_SUFFIXES or str(relative) in videos:
            members.append(relative)
    from jaxact import files

    def pack(tmp: Path) -> None:
        with tarfile.open(tmp, "w:gz") as archive:
            for relative in members:
                archive.add(out_dir / relative, arcname=str(relative))

    return files.atomic_write(bundle, pack)


# ------------------------------------------------------------------------------------------------------ CLI
def parse_stages(items: Sequence[str], policies: Sequence[str]) -> list[tuple[str, tuple[str, ...]]]:
    """['collect', 'train-act', 'eval'] -> [('collect', policies), ('train', ('act',)), ('eval', policies)]."""
    stages = []
    for item in items or DEFAULT_STAGES:
        stage, _, name = item.partition("-") if item.startswith(("train-", "eval-")) else (item, "", "")
        if stage not in STAGES:
            raise StudyError(f"unknown stage {item!r}; expected one of {STAGES} or train-NAME / eval-NAME")
        if name and name not in RECIPES:
            raise StudyError(f"stage {item!r}: unknown policy {name!r}; the recipes are {sorted(RECIPES)}")
        stages.append((stage, (name,) if name else tuple(policies)))
    return stages


def parse_set(items: Sequence[str], recipes: Mapping[str, PolicyRecipe], smoke: bool) -> dict[str, PolicyRecipe]:
    """``--set act.train.steps=20000`` / ``--set bc.model.dropout=0.2``: recipes with those fields replaced."""
    recipes = dict(recipes)
    for item in items:
        key, sep, value = item.partition("=")
        parts = key.split(".")
        if not sep or len(parts) != 3 or parts[1] not in ("model", "train"):
            raise StudyError(f"--set expects NAME.model.FIELD=VALUE or NAME.train.FIELD=VALUE, got {item!r}")
        name, part, field = parts
        if name not in recipes:
            raise StudyError(f"--set {item!r}: unknown policy {name!r}; the recipes are {sorted(recipes)}")
        try:
            parsed = json.loads(value)
        except json.JSONDecodeError:
            parsed = value
        if isinstance(parsed, list):
            parsed = tuple(parsed)
        recipe = recipes[name]
        target = ("smoke_" if smoke else "") + part
        recipes[name] = dataclasses.replace(recipe, **{target: {**getattr(recipe, target), field: parsed}})
    return recipes


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("stages", nargs="*", metavar="STAGE",
                        help=f"any of {', '.join(STAGES)}, train-NAME, eval-NAME (default: {' '.join(DEFAULT_STAGES)})")
    parser.add_argument("--out", type=Path, required=True, help="the run folder (created; later calls resume it)")
    parser.add_argument("--policies", "--only", nargs="+", default=["act", "bc"], metavar="NAME",
                        help=f"recipes to train / evaluate, of {', '.join(RECIPES)} (default: act bc)")
    parser.add_argument("--smoke", action="store_true", help="tiny sizes: every stage on a 2-core CPU in minutes")
    parser.add_argument("--time-budget-s", type=float, default=None,
                        help="wall seconds this call may take: training stops in time (checkpointed, resumed by the "
                             "next call) and evaluations that no longer fit wait for the next call")
    parser.add_argument("--reserve-s", type=float, default=45.0,
                        help="seconds of the budget kept for saving and writing results (default: %(default)s)")
    parser.add_argument("--leave-after-training-s", type=float, default=0.0,
                        help="with --time-budget-s: seconds a training leaves for the stages after it in the same "
                             "call (e.g. 'train-act eval-act' in one call; default: %(default)s)")
    parser.add_argument("--backbone-weights", default=None,
                        help="ResNet-18 init: 'imagenet' (torchvision's file, downloaded once, hash-checked; the "
                             "default without --smoke), 'none' (random; the default with --smoke), a path or a URL")
    parser.add_argument("--strict-weights", action="store_true",
                        help="fail if the backbone weights cannot be had (default: random init, said everywhere)")
    parser.add_argument("--allow-partial", action="store_true",
                        help="evaluate a policy whose training has not reached its end (its current checkpoint)")
    parser.add_argument("--set", action="append", default=[], metavar="NAME.model|train.FIELD=VALUE",
                        help="change a recipe field, e.g. act.train.compute_dtype=bfloat16 (JSON values; repeatable)")
    parser.add_argument("--episodes", type=int, default=None, help="evaluation episodes per condition (default 200)")
    parser.add_argument("--conditions", nargs="+", default=None, help="conditions to evaluate (default: all five)")
    parser.add_argument("--de-counts", type=int, nargs="+", default=None,
                        help="demonstration counts of the data-efficiency curve (default 10 25 50 100)")
    parser.add_argument("--write-docs", type=Path, default=None, metavar="PAGE",
                        help="with report: rewrite PAGE's '## Study reproduction' section from results.json")
    parser.add_argument("--bundle", type=Path, default=None, metavar="FILE.tar.gz",
                        help="with report: also pack the records, figures and chosen videos (no data or models) "
                             "into one archive; unpacked into an empty folder, 'report --out FOLDER' runs there")
    parser.add_argument("--quiet", action="store_true", help="no progress lines")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    start = time.monotonic()
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    try:
        changes = {}
        if args.episodes is not None:
            changes["eval_episodes"] = args.episodes
        if args.conditions is not None:
            changes["conditions"] = tuple(args.conditions)
        if args.de_counts is not None:
            changes["de_counts"] = tuple(args.de_counts)
        config = (StudyConfig.smoke if args.smoke else StudyConfig.study)(**changes)
        recipes = parse_set(args.set, RECIPES, args.smoke)
        unknown = [p for p in args.policies if p not in recipes]
        if unknown:
            raise StudyError(f"--policies: unknown {unknown}; the recipes are {sorted(recipes)}")
        stages = parse_stages(args.stages, args.policies)
        weights = args.backbone_weights or ("none" if args.smoke else "imagenet")
        study = Study(args.out, config, tuple(args.policies), Budget(args.time_budget_s, reserve_s=args.reserve_s,
                                                                     after_training_s=args.leave_after_training_s,
                                                                     start=start),
                      weights, strict_weights=args.strict_weights, allow_partial=args.allow_partial,
                      progress=not args.quiet, recipes=recipes,
                      min_train_start_s=30.0 if args.smoke else 120.0, eval_estimate_s=10.0 if args.smoke else 120.0)
        study.open_folder(argv)
        run_stages(study, stages, docs_page=args.write_docs, bundle=args.bundle)
    except (StudyError, OSError, ValueError) as err:
        print(f"reproduce_study: error: {err}", file=sys.stderr)
        return 1
    print(f"[study] done in {time.monotonic() - start:.0f} s; the run folder is {args.out}")
    return 0


def _command(argv: Sequence[str]) -> str:
    return " ".join(["python examples/reproduce_study.py", *argv])


def run_stages(study: Study, stages: Sequence[tuple[str, tuple[str, ...]]], *, docs_page: Path | None = None,
               command: str | None = None, bundle: Path | None = None) -> None:
    """Run the stages in order; each one skips what the run folder already holds."""
    for stage, names in stages:
        if stage == "collect":
            study.collect()
        elif stage == "train":
            for name in dict.fromkeys(study.recipe(n).training_name for n in names):
                study.train(name)
        elif stage == "eval":
            for name in names:
                study.evaluate(name)
        elif stage == "data-efficiency":
            study.data_efficiency()
        elif stage == "report":
            write_report(study, docs_page=docs_page, command=command, bundle=bundle)


if __name__ == "__main__":
    sys.exit(main())
