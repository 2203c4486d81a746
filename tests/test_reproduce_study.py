"""examples/reproduce_study.py stage by stage: the study's presets, a training stopped by its time budget and
resumed, evaluations kept per checkpoint, the report and the results page, the backbone-weights flag.

The whole script at smoke sizes (``python examples/reproduce_study.py --smoke --out DIR``) compiles several MJX
rollouts, minutes on a 2-core CPU, so it runs from the command line; here the sim stages get a stand-in for
``jaxact.sim.evaluate`` and the training stage trains the tiny BC on a 3-episode fixture dataset.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import importlib.util
import json
import shutil
import struct
import sys
from pathlib import Path

import numpy as np
import pytest

from jaxact.features import ACTION, CAMERA_TOP, CAMERA_WRIST, OBS_STATE
from jaxact.sim.evaluate import EvalResult, wilson_interval

ROOT = Path(__file__).resolve().parents[1]
FIXTURE_DATASET = ROOT / "tests" / "fixtures" / "datasets" / "lerobot06_v30_h264"  # 3 episodes: 12, 17, 9 frames


@functools.lru_cache(maxsize=None)
def script():
    """examples/reproduce_study.py as a module (registered, so its dataclasses resolve their module)."""
    spec = importlib.util.spec_from_file_location("jaxact_examples_reproduce_study",
                                                  ROOT / "examples" / "reproduce_study.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def smoke_study(out_dir: Path, *, budget=None, **kwargs):
    m = script()
    config = kwargs.pop("config", None) or m.StudyConfig.smoke()
    study = m.Study(out_dir, config, kwargs.pop("policies", ("act", "bc")), budget or m.Budget(None),
                    kwargs.pop("backbone_spec", "none"), progress=False, **kwargs)
    study.open_folder(["--smoke", "--out", str(out_dir)])
    return study


def with_fixture_dataset(study) -> None:
    """The 3-episode fixture stands in for the collected demonstrations (smoke split 1 / 1 / 1)."""
    shutil.copytree(FIXTURE_DATASET, study.dataset_dir, ignore=shutil.ignore_patterns("golden_*"))
    script().write_json(study.dataset_dir.with_name("dataset.collect.json"), {"episodes": 3, "attempts": 3})


# --------------------------------------------------------------------------------------------------- presets
def test_the_study_preset_and_recipes_are_the_issues_settings():
    from jaxact.models.bc import BCConfig
    from jaxact.models.train import TrainConfig
    from jaxact.sim import CONDITIONS, EnvConfig
    from jaxact.sim.expert import ExpertConfig

    m = script()
    config = m.StudyConfig.study()
    assert (config.episodes, config.split, config.seed, config.eval_seed) == (50, (40, 5, 5), 0, 1)
    assert config.eval_episodes >= 200 and config.conditions == CONDITIONS
    assert config.env == EnvConfig.study() and config.expert == ExpertConfig.teleop()
    assert config.de_counts == (10, 25, 50, 100)

    act = m.RECIPES["act"]
    act_train = act.train_config(smoke=False)
    assert act.model_overrides(smoke=False) == {} and act.select == "last"  # ACTConfig's defaults, final checkpoint
    assert act_train == TrainConfig.act_study(eval_every=5_000, save_every=5_000)
    assert (act_train.optimizer, act_train.lr, act_train.backbone_lr, act_train.weight_decay, act_train.batch_size,
            act_train.steps, act_train.grad_clip_norm) == ("adamw", 1e-5, 1e-5, 1e-4, 8, 100_000, 10.0)

    bc = m.RECIPES["bc"]
    bc_train = bc.train_config(smoke=False)
    assert bc.model_overrides(smoke=False) == {} and bc.select == "best"
    study_bc = BCConfig()
    assert (study_bc.image_size, study_bc.hidden_dims, study_bc.dropout, study_bc.ema_alpha,
            study_bc.backbone) == ((224, 224), (512, 256), 0.1, 0.5, "resnet18")
    assert (bc_train.optimizer, bc_train.lr, bc_train.batch_size, bc_train.grad_clip_norm, bc_train.steps,
            bc_train.early_stopping_patience) == ("adam", 1e-5, 32, 10.0, 30_000, 5)

    assert BCConfig(**m.RECIPES["bc_chunked"].model_overrides(smoke=False)) == BCConfig.chunked()
    variant = m.RECIPES["act_te"]
    assert variant.trained_as == "act" and variant.execution == {"n_action_steps": 1, "temporal_ensemble_coeff": 0.01}
    assert m.RECIPES["bc"].uses_resnet18(smoke=False) and not m.RECIPES["bc"].uses_resnet18(smoke=True)


def test_demonstration_counts_split_as_the_study_did():
    m = script()
    assert {n: m.demo_split(n) for n in (2, 3, 10, 25, 50, 100)} == {
        2: (1, 1), 3: (2, 1), 10: (8, 1), 25: (20, 3), 50: (40, 5), 100: (80, 10)}
    with pytest.raises(m.StudyError, match="at least 2"):
        m.demo_split(1)
    with pytest.raises(m.StudyError, match="de_counts"):
        m.StudyConfig.smoke(de_counts=(1, 3))
    with pytest.raises(m.StudyError, match="split"):
        m.StudyConfig.smoke(split=(2, 1, 1))


def test_stages_policies_and_recipe_changes_parse_with_clear_errors():
    m = script()
    assert m.parse_stages([], ["act", "bc"]) == [(s, ("act", "bc")) for s in m.DEFAULT_STAGES]
    assert m.parse_stages(["collect", "train-act", "eval-bc", "report"], ["act", "bc"]) == [
        ("collect", ("act", "bc")), ("train", ("act",)), ("eval", ("bc",)), ("report", ("act", "bc"))]
    with pytest.raises(m.StudyError, match="unknown stage 'fit'"):
        m.parse_stages(["fit"], ["act"])
    with pytest.raises(m.StudyError, match="unknown policy 'dp'"):
        m.parse_stages(["train-dp"], ["act"])
    recipes = m.parse_set(["act.train.compute_dtype=bfloat16", "bc.model.hidden_dims=[64, 32]"], m.RECIPES, False)
    assert recipes["act"].train_config(False).compute_dtype == "bfloat16"
    assert recipes["bc"].model_overrides(False) == {"hidden_dims": (64, 32)}
    assert m.RECIPES["act"].train_config(False).compute_dtype == "float32"  # the module's recipes are untouched
    smoke = m.parse_set(["bc.train.steps=7"], m.RECIPES, True)
    assert smoke["bc"].train_config(True).steps == 7 and smoke["bc"].train_config(False).steps == 30_000
    for bad in ("act.steps=3", "act.optim.lr=1", "dp.train.steps=3"):
        with pytest.raises(m.StudyError, match="--set"):
            m.parse_set([bad], m.RECIPES, False)


def test_the_budget_keeps_its_reserve():
    m = script()
    now = [100.0]
    budget = m.Budget(60.0, reserve_s=10.0, clock=lambda: now[0])
    assert budget.left_s() == 60.0 and budget.allows(50.0) and not budget.allows(51.0)
    now[0] = 149.0
    assert not budget.training_should_stop(1)
    now[0] = 150.0
    assert budget.training_should_stop(2) and budget.left_s() == 10.0
    unlimited = m.Budget(None)
    assert unlimited.allows(1e9) and not unlimited.training_should_stop(1)
    # a training that leaves 20 s for its evaluation in the same call stops 20 s before the reserve
    now[0] = 100.0
    leaving = m.Budget(60.0, reserve_s=10.0, after_training_s=20.0, clock=lambda: now[0])
    now[0] = 129.0
    assert not leaving.training_should_stop(1) and leaving.allows(20.0)
    now[0] = 130.0
    assert leaving.training_should_stop(2) and leaving.allows(20.0) and not leaving.allows(20.5)
    with pytest.raises(m.StudyError, match="--leave-after-training-s"):
        m.Budget(60.0, after_training_s=-1.0)


def test_a_run_folder_keeps_its_dataset_settings_and_a_foreign_folder_is_refused(tmp_path):
    m = script()
    study = smoke_study(tmp_path / "run")
    record = json.loads((tmp_path / "run" / m.STUDY_FILE).read_text())
    assert record["dataset_settings"]["is_smoke"] is True and len(record["calls"]) == 1
    assert record["calls"][0]["platform"] == "cpu"
    smoke_study(tmp_path / "run", config=m.StudyConfig.smoke(eval_episodes=5))  # evaluation sizes may change
    assert len(json.loads((tmp_path / "run" / m.STUDY_FILE).read_text())["calls"]) == 2
    with pytest.raises(m.StudyError, match=r"made with --smoke and other dataset settings \(\['env', 'episodes', 'expert', 'idle_tail_s', 'is_smoke'\]"):
        smoke_study(tmp_path / "run", config=m.StudyConfig.study())
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep me")
    with pytest.raises(m.StudyError, match="not empty and holds no study.json"):
        smoke_study(tmp_path / "mine")
    assert (tmp_path / "mine" / "notes.txt").read_text() == "keep me"
    assert study.config.is_smoke


# ----------------------------------------------------------------------------------------------------- train
class StopAtStep:
    """A budget that runs out after ``step`` updates (what the wall clock does on a GPU)."""

    after_training_s = 0.0

    def __init__(self, step):
        self.step = step

    def left_s(self):
        return 1e9

    def allows(self, needed_s):
        return True

    def training_should_stop(self, step):
        return step >= self.step


def test_training_stops_at_the_budget_with_a_checkpoint_and_the_next_call_resumes_it(tmp_path):
    from jaxact.models.train import read_metrics

    m = script()
    first = smoke_study(tmp_path / "run", budget=StopAtStep(1))
    with_fixture_dataset(first)
    status = first.train("bc")
    assert status["complete"] is False and status["step"] == 1 and status["steps"] == 4
    assert status["backbone"]["init"] == "random" and "not a ResNet-18" in status["backbone"]["note"]
    assert status["split"] == [1, 1, 1] and len(status["split_episodes"]["train"]) == 1
    run_dir = tmp_path / "run" / "train" / "bc"
    assert (run_dir / "checkpoints" / "1").is_dir() and (run_dir / "policy" / "policy.json").is_file()

    second = smoke_study(tmp_path / "run")
    status = second.train("bc")
    assert status["complete"] is True and status["step"] == 4
    assert [(c["from_step"], c["to_step"]) for c in status["calls"]] == [(0, 1), (1, 4)]
    train_steps = [r["step"] for r in read_metrics(run_dir / "metrics.jsonl") if r["split"] == "train"]
    assert train_steps == [1, 2, 3, 4]  # resumed exactly where the budget stopped it
    assert second.train("bc") == status  # a finished run is left alone
    assert not (run_dir / "frame_cache").exists()
    with pytest.raises(m.StudyError, match="evaluated from the act run"):
        second.train("act_te")


def test_the_backbone_flag_takes_imagenet_a_url_or_a_path_and_says_when_it_falls_back(tmp_path, monkeypatch):
    from jaxact.models import pipeline, weights

    m = script()
    monkeypatch.setenv(weights.CACHE_ENV, str(tmp_path / "cache"))
    payload = b"stand-in ResNet-18 file"
    served = tmp_path / "server" / f"resnet18-{hashlib.sha256(payload).hexdigest()[:8]}.pth"
    served.parent.mkdir()
    served.write_bytes(payload)
    seen = []

    def fake_train_policy(dataset, run_dir, **kwargs):
        seen.append(kwargs)
        fit = type("Fit", (), dict(step=4, stopped_early=False, best_step=4, best_val_mae=1.0))()
        return type("Trained", (), dict(fit=fit, split={"train": np.array([0]), "val": np.array([1])}))()

    monkeypatch.setattr(pipeline, "train_policy", fake_train_policy)
    study = smoke_study(tmp_path / "run", backbone_spec=served.as_uri())
    with_fixture_dataset(study)
    act = study.train("act")  # ACT's smoke model keeps the ResNet-18
    assert act["backbone"]["init"] == "pretrained" and seen[0]["backbone_weights"] == str(tmp_path / "cache" / served.name)
    assert act["backbone"]["sha256"] == hashlib.sha256(payload).hexdigest()
    study.train("bc")  # the smoke BC's tiny encoders take no ResNet-18 file
    assert seen[1]["backbone_weights"] is None and seen[1]["should_stop"] == study.budget.training_should_stop

    monkeypatch.setitem(weights.NAMED_WEIGHTS, "imagenet",
                        weights.WeightsFile(url=(tmp_path / "offline" / "resnet18-f37072fd.pth").as_uri()))
    offline = smoke_study(tmp_path / "run2", backbone_spec="imagenet")
    record = offline.backbone()
    assert record["init"] == "random" and "imagenet weights could not be had" in record["note"]
    assert any("WARNING" in line for line in offline.messages)
    strict = smoke_study(tmp_path / "run3", backbone_spec="imagenet", strict_weights=True)
    with pytest.raises(weights.WeightsError, match="download failed"):
        strict.backbone()


# ------------------------------------------------------------------------------------------------------ eval
def fake_rate(successes, episodes):
    lo, hi = wilson_interval(successes, episodes)
    return {"rate": successes / episodes, "ci95": (lo, hi), "successes": successes, "episodes": episodes}


class FakeEvaluate:
    """Stands in for jaxact.sim.evaluate: same arguments, an EvalResult, summary.json and named mp4s."""

    def __init__(self, full_by_condition):
        self.full_by_condition, self.calls = full_by_condition, []

    def __call__(self, policy, condition, num_episodes, seed, batch_size, *, env_config, out_dir, num_videos,
                 verbose):
        self.calls.append((condition, num_episodes, seed))
        full = self.full_by_condition[condition]
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True)
        videos = []
        for v, outcome in enumerate(("full", "fail")[:num_videos]):
            videos.append(str(out_dir / f"episode_{v:03d}_{outcome}.mp4"))
            Path(videos[-1]).write_bytes(b"\x00\x00\x00\x18ftypmp42 stand-in video")
        summary = {"policy": "Fake", "condition": condition, "num_episodes": num_episodes, "seed": seed}
        return EvalResult(pick=fake_rate(min(num_episodes, full + 1), num_episodes),
                          place=fake_rate(full, num_episodes), full=fake_rate(full, num_episodes), episodes=[],
                          summary=summary, video_paths=videos)


RANDOM_INIT = {"requested": "none", "path": None, "init": "random", "note": None}


def trained(study, name, step=4, complete=True, prefix="", val=(1,), backbone=RANDOM_INIT):
    status = {"complete": complete, "step": step, "steps": 4, "stopped_early": False, "best_step": step,
              "best_val_mae": 3.5, "split": [1, 1, 1], "dataset": str(study.dataset_dir),
              "split_episodes": {"train": [0], "val": list(val), "test": [2]},
              "backbone": backbone,
              "calls": [{"from_step": 0, "to_step": step, "wall_s": 12.0}]}
    script().write_json(study.train_dir(name, prefix) / script().TRAIN_STATUS, status)


def test_evaluations_are_kept_per_checkpoint_and_wait_for_the_budget(tmp_path, monkeypatch):
    import jaxact.sim

    m = script()
    fake = FakeEvaluate({"in_distribution": 1, "lighting": 0})
    monkeypatch.setattr(jaxact.sim, "evaluate", fake)
    config = m.StudyConfig.smoke(conditions=("in_distribution", "lighting"))
    study = smoke_study(tmp_path / "run", config=config)
    monkeypatch.setattr(m.Study, "load", lambda self, name, prefix="": (object(), None))
    assert study.evaluate("act") == {} and "not trained yet" in study.messages[-1]
    trained(study, "act", complete=False)
    assert study.evaluate("act") == {} and "--allow-partial" in study.messages[-1]
    trained(study, "act")
    done = study.evaluate("act")
    assert fake.calls == [("in_distribution", 2, 1), ("lighting", 2, 1)]
    assert done["in_distribution"]["full"]["successes"] == 1 and done["lighting"]["full"]["rate"] == 0.0
    record = json.loads((tmp_path / "run" / "eval" / "act" / "lighting" / m.EVAL_STATUS).read_text())
    assert record["training_step"] == 4 and record["videos"] == ["eval/act/lighting/episode_000_full.mp4",
                                                                 "eval/act/lighting/episode_001_fail.mp4"]
    assert study.evaluate("act") == done and len(fake.calls) == 2  # nothing new to evaluate
    trained(study, "act", step=6)  # the training went on: its new checkpoint is evaluated again
    now = [0.0]
    study.budget = m.Budget(100.0, reserve_s=0.0, clock=lambda: now[0])
    study.eval_estimate_s = 60.0
    original = fake.__call__

    def slow(*args, **kwargs):
        now[0] += 50.0  # each evaluation takes 50 s of the 100 s budget
        return original(*args, **kwargs)

    monkeypatch.setattr(jaxact.sim, "evaluate", slow)
    partial = study.evaluate("act")
    assert [c[0] for c in fake.calls[2:]] == ["in_distribution"]  # lighting (>= 60 s) no longer fits in 50 s
    assert partial["in_distribution"]["training_step"] == 6 and "rerun to go on" in study.messages[-1]


# ---------------------------------------------------------------------------------------------------- report
def act_metrics():
    records = []
    for step in range(1, 5):
        records.append({"step": step, "split": "train", "loss": 3.0 / step, "l1_loss": 1.0 / step,
                        "kld_loss": 0.2 / step})
    records.append({"step": 4, "split": "val", "val_loss": 0.9, "val_l1_loss": 0.8, "val_mae": 6.0})
    return records


def bc_metrics():
    records = [{"step": s, "split": "train", "loss": 1 / s, "mse": 1 / s, "mae": 9 / s} for s in range(1, 5)]
    return records + [{"step": 4, "split": "val", "val_loss": 1.1, "val_mse": 1.1, "val_mae": 7.5}]


def cache_trajectories(study, name, step=4):
    rng = np.random.default_rng(1)
    demonstrated = np.cumsum(rng.normal(size=(17, 6)), axis=0)
    path = study.out_dir / "figures" / f"{name}_trajectories.npz"
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, training_step=step, episodes=np.array([1]), predicted_1=demonstrated + 0.5,
             demonstrated_1=demonstrated)


def png_size(path):
    data = Path(path).read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    return struct.unpack(">II", data[16:24])


def test_the_report_writes_every_number_the_table_figures_and_the_results_page_section(tmp_path, monkeypatch):
    import jaxact.sim

    m = script()
    config = m.StudyConfig.smoke(conditions=("in_distribution", "lighting"))
    study = smoke_study(tmp_path / "run", config=config, policies=("act", "bc", "act_te"))
    monkeypatch.setattr(jaxact.sim, "evaluate", FakeEvaluate({"in_distribution": 2, "lighting": 1}))
    monkeypatch.setattr(m.Study, "load", lambda self, name, prefix="": (object(), None))
    for name, metrics in (("act", act_metrics()), ("bc", bc_metrics())):
        fallback = {"requested": "imagenet", "path": None, "init": "random",
                    "note": "the imagenet weights could not be had (offline)"}
        # trajectory figures of ACT only (drawing is slow); BC's run asked for ImageNet weights it could not have
        trained(study, name, val=(1,) if name == "act" else (), backbone=RANDOM_INIT if name == "act" else fallback)
        run_dir = study.train_dir(name)
        (run_dir / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in metrics))
    cache_trajectories(study, "act")
    for name in ("act", "bc", "act_te"):
        study.evaluate(name)
    for count in (2, 3):
        trained(study, "act", prefix=f"data_efficiency/n{count}")
        study.evaluate("act", ("in_distribution",), prefix=f"data_efficiency/n{count}", episodes=2)
    page = tmp_path / "docs" / "results.md"
    page.parent.mkdir()
    page.write_text("# Results\n\nIntro.\n\n## Study reproduction\n\nNot run yet.\n\n## From a fresh clone\n\nKept.\n")

    (study.train_dir("act") / "checkpoints" / "4").mkdir(parents=True)
    (study.train_dir("act") / "checkpoints" / "4" / "state.json").write_text("{}")  # a model: not bundled
    bundle = tmp_path / "out" / "study_report.tar.gz"
    results = m.write_report(study, docs_page=page, command="python examples/reproduce_study.py --out runs/study",
                             bundle=bundle)

    saved = json.loads((tmp_path / "run" / m.RESULTS_FILE).read_text())
    assert saved == json.loads(json.dumps(results))
    assert set(saved["policies"]) == {"act", "bc", "act_te"}
    assert saved["policies"]["act_te"]["recipe"]["execution"]["temporal_ensemble_coeff"] == 0.01
    assert saved["policies"]["bc"]["evaluation"]["lighting"]["full"]["successes"] == 1
    assert saved["policies"]["act"]["metrics"]["last_val"]["val_mae"] == 6.0
    assert saved["data_efficiency"]["act"]["3"]["evaluation"]["in_distribution"]["full"]["episodes"] == 2
    assert saved["study_reported"]["act"]["full"] == 0.6 and saved["calls"][0]["argv"][0] == "--smoke"
    rows = [line for line in saved["table"].splitlines() if line.startswith("| ACT (LeRobot defaults) |")]
    assert rows == ["| ACT (LeRobot defaults) | in_distribution | 2 | 100.0% [34.2, 100.0] | 100.0% [34.2, 100.0] | "
                    "100.0% [34.2, 100.0] |",
                    "| ACT (LeRobot defaults) | lighting | 2 | 100.0% [34.2, 100.0] | 50.0% [9.5, 90.5] | "
                    "50.0% [9.5, 90.5] |"]
    assert "| ACT (LeRobot defaults) | 100.0% [34.2, 100.0] | 100.0% [34.2, 100.0] |" in saved["data_efficiency_table"]
    expected_figures = {"act_losses", "act_trajectories", "act_joint_error", "bc_curves", "success", "data_efficiency"}
    assert set(saved["figures"]) == expected_figures
    for path in saved["figures"].values():
        width, height = png_size(tmp_path / "run" / path)
        assert width >= 500 and height >= 250
    assert saved["videos"]["act"] == {"success": ["eval/act/in_distribution/episode_000_full.mp4",
                                                  "eval/act/lighting/episode_000_full.mp4"],
                                      "failure": ["eval/act/in_distribution/episode_001_fail.mp4",
                                                  "eval/act/lighting/episode_001_fail.mp4"]}

    section = (tmp_path / "run" / "results.md").read_text()
    assert section.startswith("## Study reproduction\n") and "smoke sizes" in section
    assert "| card | cpu |" in section
    assert ("| backbone | ACT (LeRobot defaults): random init (`--backbone-weights none`); BC (the study's): "
            "**random init**: the imagenet weights could not be had (offline) |") in section

    text = page.read_text()
    assert text.startswith("# Results\n\nIntro.\n\n## Study reproduction\n") and "Not run yet." not in text
    assert text.endswith("## From a fresh clone\n\nKept.\n")
    assert "`python examples/reproduce_study.py --out runs/study`" in text
    assert "![success](study/success_by_condition.png)" in text
    assert "[success 1](study/act_in_distribution_episode_000_full.mp4)" in text
    assets = page.parent / "study"
    assert (assets / "success_by_condition.png").is_file()
    assert (assets / "act_in_distribution_episode_000_full.mp4").is_file()
    with pytest.raises(m.StudyError, match="no such page"):
        m.write_report(study, docs_page=tmp_path / "missing.md")

    # The bundle carries what the report needs, without models, to a folder elsewhere.
    import tarfile

    with tarfile.open(bundle) as archive:
        names = archive.getnames()
        archive.extractall(tmp_path / "elsewhere", filter="data")
    assert "results.json" in names and "figures/act_trajectories.npz" in names and "train/act/metrics.jsonl" in names
    assert "eval/act/in_distribution/episode_000_full.mp4" in names and not any("checkpoints" in n for n in names)
    moved = smoke_study(tmp_path / "elsewhere", config=config, policies=("act", "bc", "act_te"))
    again = m.collect_results(moved)
    assert again["policies"].keys() == results["policies"].keys()
    assert m._rates_table(again, config.conditions) == m._rates_table(results, config.conditions)


def test_validation_trajectories_feed_every_recorded_frame_in_fixed_size_batches():
    m = script()
    seen_batches = []

    class EchoPolicy:
        spec = type("Spec", (), {"image_keys": (CAMERA_TOP, CAMERA_WRIST)})()

        def predict_chunk(self, obs):
            assert obs[CAMERA_TOP].shape[1:] == (48, 64, 3) and obs[CAMERA_WRIST].shape[1:] == (32, 48, 3)
            seen_batches.append(obs[OBS_STATE].shape[0])
            return np.asarray(obs[OBS_STATE])[:, None, :] + 1.0  # (B, 1, A): the state plus one

    from jaxact.data import open_dataset

    trajectories = m.validation_trajectories(EchoPolicy(), FIXTURE_DATASET, [1, 2], batch_size=8)
    ds = open_dataset(FIXTURE_DATASET)
    for episode, length in ((1, 17), (2, 9)):
        predicted, demonstrated = trajectories[episode]
        columns = ds.episode_columns(episode)
        np.testing.assert_allclose(predicted, columns[OBS_STATE] + 1.0)
        np.testing.assert_array_equal(demonstrated, columns[ACTION])
        assert predicted.shape == (length, 6)
    assert seen_batches == [8] * 5  # 17 = 8 + 8 + 1 (padded), 9 = 8 + 1 (padded)


def test_the_command_reports_bad_arguments_and_writes_an_empty_report(tmp_path, capsys):
    m = script()
    assert m.main(["bogus", "--smoke", "--out", str(tmp_path / "a")]) == 1
    assert "unknown stage 'bogus'" in capsys.readouterr().err
    assert m.main(["--smoke", "--out", str(tmp_path / "b"), "--policies", "dp"]) == 1
    assert "--policies: unknown ['dp']" in capsys.readouterr().err
    assert m.main(["report", "--smoke", "--quiet", "--out", str(tmp_path / "c")]) == 0
    results = json.loads((tmp_path / "c" / m.RESULTS_FILE).read_text())
    assert results["policies"] == {} and results["table"] is None
    assert "No policy has been evaluated yet." in (tmp_path / "c" / "results.md").read_text()
    assert dataclasses.asdict(m.StudyConfig.smoke())["episodes"] == results["config"]["episodes"]
