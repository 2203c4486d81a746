"""jaxact's main job, end to end on a CPU with built-in defaults: demonstrations -> ACT -> batched sim evaluation.

    python examples/quickstart.py [--out runs/quickstart] [--episodes 10] [--steps 500] [--eval-episodes 24]

1. collect: the scripted expert's completed episodes in the SO-101 pick-and-place scene (C MuJoCo physics on a
   CPU, MJX on a GPU: ``EnvConfig(physics="auto")``; rendered in JAX), written as a
   LeRobotDataset v3.0 (``jaxact.sim.collect``: cameras top and wrist, 6-D state and action in degrees /
   gripper 0-100, 10 fps);
2. train: a small ACT (the real ResNet-18 + transformer + CVAE, narrower and shorter-chunked than LeRobot's
   default) with the real training loop (``jaxact.models.pipeline.train_policy`` -> ``fit``: episode split,
   train-split statistics, orbax checkpoints, metrics.jsonl, loss.png), the best checkpoint exported as a policy;
3. evaluate: ACT and the scripted expert on the same held-out in-distribution episodes (a seed the
   demonstrations did not use), all worlds of a batch in one jitted rollout (``jaxact.sim.evaluate``);
4. print the pick / place / full table with Wilson 95% intervals and where every output is.

The defaults are a smoke run sized for a 2-core CPU (about 15 minutes at most): a few demonstrations and a few
hundred updates from a randomly initialised backbone, so expect the ACT row to sit far below the expert's.
Larger runs: ``--episodes 50 --steps 20000 --eval-episodes 100`` (a GPU helps).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import sys
import time
from pathlib import Path
from typing import Any

REPORT_FILE = "quickstart.json"


@dataclasses.dataclass(frozen=True)
class QuickstartConfig:
    """Sizes of the quickstart run.

    episodes: demonstrations written. image_size: (height, width) of both cameras in pixels; 72x96 gives a 3x3
    ResNet-18 layer4 map (XLA's CPU convolutions are very slow on maps with a side of 2, as 48x64 or 64x64
    would give). episode_steps: control steps per episode (10 Hz). collect_batch_size: worlds simulated at once
    while collecting: a little above ``episodes``, since the expert fails some scenes and only completed
    episodes are written.
    val_episodes: demonstrations held out for validation (best checkpoint by val MAE).
    steps / batch_size / lr: ACT updates, samples per update, AdamW learning rate (backbone too).
    chunk_size / n_action_steps: actions predicted per call / executed from each chunk.
    dim_model, n_heads, dim_feedforward, n_encoder_layers, n_vae_encoder_layers, latent_dim: the small ACT.
    eval_episodes / eval_batch_size: evaluation episodes per policy / worlds per ACT rollout batch.
    seed: demonstrations, split and training; eval_seed: the evaluation episodes (different initial scenes).
    """

    episodes: int = 10
    image_size: tuple[int, int] = (72, 96)
    episode_steps: int = 80
    collect_batch_size: int = 12
    val_episodes: int = 1
    steps: int = 500
    batch_size: int = 8
    lr: float = 1e-4
    chunk_size: int = 20
    n_action_steps: int = 10
    dim_model: int = 128
    n_heads: int = 4
    dim_feedforward: int = 512
    n_encoder_layers: int = 2
    n_vae_encoder_layers: int = 2
    latent_dim: int = 16
    log_every: int = 25
    eval_every: int | None = None  # None: validate at the end only
    eval_episodes: int = 24
    eval_batch_size: int = 12
    num_videos: int = 2
    seed: int = 0
    eval_seed: int = 1

    def __post_init__(self):
        object.__setattr__(self, "image_size", tuple(int(v) for v in self.image_size))
        for name in ("episodes", "steps", "batch_size", "eval_episodes", "eval_batch_size", "collect_batch_size",
                     "chunk_size", "n_action_steps", "episode_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"QuickstartConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.val_episodes >= self.episodes:
            raise ValueError(f"QuickstartConfig: val_episodes={self.val_episodes} leaves no training episodes of "
                             f"episodes={self.episodes}")

    def act_overrides(self) -> dict[str, Any]:
        return dict(chunk_size=self.chunk_size, n_action_steps=self.n_action_steps, dim_model=self.dim_model,
                    n_heads=self.n_heads, dim_feedforward=self.dim_feedforward,
                    n_encoder_layers=self.n_encoder_layers, n_vae_encoder_layers=self.n_vae_encoder_layers,
                    latent_dim=self.latent_dim)


def run_quickstart(config: QuickstartConfig, out_dir: str | Path, *, progress: bool = True) -> dict[str, Any]:
    """Collect, train, evaluate; write everything under ``out_dir`` and return the report (also ``quickstart.json``).

    The report holds the rate tables (``rates``: policy -> subtask -> rate / ci95 / successes), the training
    summary, the phase times in seconds, the files written and the config.
    """
    from jaxact.cli import format_rate_table
    from jaxact.models.pipeline import train_policy
    from jaxact.models.train import TrainConfig, read_metrics
    from jaxact.sim import EnvConfig, ScriptedExpert, collect, evaluate

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    env_config = EnvConfig(episode_steps=config.episode_steps, top_size_hw=config.image_size,
                           wrist_size_hw=config.image_size)
    times_s: dict[str, float] = {}

    def say(message: str) -> None:
        if progress:
            print(f"[quickstart] {message}", flush=True)

    start = time.perf_counter()
    say(f"1/4 collecting {config.episodes} expert demonstrations at {config.image_size[0]}x{config.image_size[1]}")
    expert = ScriptedExpert(control_hz=env_config.control_hz)
    collected = collect(config.episodes, out_dir / "dataset", seed=config.seed, batch_size=config.collect_batch_size,
                        env_config=env_config, expert=expert, verbose=progress)
    times_s["collect"] = time.perf_counter() - start

    start = time.perf_counter()
    say(f"2/4 training a small ACT for {config.steps} steps (batch {config.batch_size}, lr {config.lr:g})")
    train_config = TrainConfig.act_study(
        steps=config.steps, batch_size=config.batch_size, lr=config.lr, backbone_lr=config.lr, seed=config.seed,
        log_every=min(config.log_every, config.steps), eval_every=config.eval_every or config.steps,
        save_every=config.steps, keep_checkpoints=1, data_parallel=False)
    split = (config.episodes - config.val_episodes, config.val_episodes, 0)
    trained = train_policy(out_dir / "dataset", out_dir / "train", model_type="act",
                           model_overrides=config.act_overrides(), train_config=train_config, split=split,
                           split_seed=config.seed, progress=progress)
    metrics = read_metrics(out_dir / "train" / "metrics.jsonl")
    train_records = [r for r in metrics if r.get("split") == "train"]
    times_s["train"] = time.perf_counter() - start

    start = time.perf_counter()
    say(f"3/4 evaluating the scripted expert on {config.eval_episodes} held-out episodes (seed {config.eval_seed})")
    # The expert reads no images: only its video episodes are rendered.
    expert_result = evaluate(expert, condition="in_distribution", num_episodes=config.eval_episodes,
                             seed=config.eval_seed, batch_size=config.eval_batch_size, env_config=env_config,
                             out_dir=out_dir / "eval_expert", num_videos=config.num_videos, verbose=progress)
    times_s["eval_expert"] = time.perf_counter() - start

    start = time.perf_counter()
    say(f"4/4 evaluating ACT on the same {config.eval_episodes} episodes")
    act_result = evaluate(trained.policy, condition="in_distribution", num_episodes=config.eval_episodes,
                          seed=config.eval_seed, batch_size=config.eval_batch_size, env_config=env_config,
                          out_dir=out_dir / "eval_act", num_videos=config.num_videos, verbose=progress)
    times_s["eval_act"] = time.perf_counter() - start
    times_s["total"] = sum(times_s.values())

    results = {"scripted expert": expert_result, "ACT (quickstart)": act_result}
    report = {
        "what": "jaxact quickstart smoke run (in distribution, CPU-sized; not the study's reproduction)",
        "physics": act_result.summary["physics"],
        "config": dataclasses.asdict(config),
        "dataset": {"root": str(out_dir / "dataset"), **{k: v for k, v in collected.items() if k != "root"}},
        "train": {
            "run_dir": str(trained.run_dir), "policy_dir": str(trained.policy_dir), "steps": trained.fit.step,
            "split": {k: v.tolist() for k, v in trained.split.items()},
            "first_train_loss": train_records[0]["loss"] if train_records else None,
            "last_train_loss": train_records[-1]["loss"] if train_records else None,
            "best_step": trained.fit.best_step, "best_val_mae": trained.fit.best_val_mae,
        },
        "rates": {name: {s: {"rate": r[s]["rate"], "ci95": list(r[s]["ci95"]), "successes": r[s]["successes"],
                             "episodes": r[s]["episodes"]} for s in ("pick", "place", "full")}
                  for name, r in results.items()},
        "table": format_rate_table(results),
        "times_s": times_s,
        "files": {
            "dataset": str(out_dir / "dataset"),
            "metrics": str(out_dir / "train" / "metrics.jsonl"),
            "loss_plot": str(out_dir / "train" / "loss.png"),
            "checkpoints": str(out_dir / "train" / "checkpoints"),
            "policy": str(trained.policy_dir),
            "expert_summary": expert_result.files.get("summary"),
            "act_summary": act_result.files.get("summary"),
            "act_episodes": act_result.files.get("episodes"),
            "act_videos": list(act_result.video_paths),
            "expert_videos": list(expert_result.video_paths),
            "report": str(out_dir / REPORT_FILE),
        },
    }
    (out_dir / REPORT_FILE).write_text(json.dumps(report, indent=2, default=str) + "\n")
    return report


def print_report(report: dict[str, Any]) -> None:
    train = report["train"]
    times = report["times_s"]
    print()
    print("jaxact quickstart: in-distribution success over "
          f"{report['config']['eval_episodes']} held-out episodes (smoke run, {report['physics']} physics)")
    print(report["table"])
    print()
    loss = (f"train loss {train['first_train_loss']:.3f} -> {train['last_train_loss']:.3f}"
            if train["first_train_loss"] is not None else "no train loss logged")
    mae = f", val MAE {train['best_val_mae']:.2f} (deg / gripper units)" if train["best_val_mae"] is not None else ""
    print(f"ACT: {train['steps']} steps on {len(train['split']['train'])} demonstrations; {loss}{mae}")
    print("time: " + ", ".join(f"{k} {v:.0f} s" for k, v in times.items()))
    files = report["files"]
    print("wrote:")
    for label, key in (("dataset (LeRobotDataset v3.0)", "dataset"), ("training metrics", "metrics"),
                       ("loss plot", "loss_plot"), ("checkpoints", "checkpoints"), ("exported policy", "policy"),
                       ("ACT eval summary", "act_summary"), ("ACT per-episode table", "act_episodes"),
                       ("expert eval summary", "expert_summary"), ("report", "report")):
        print(f"  {label:<30} {files[key]}")
    for path in files["act_videos"]:
        print(f"  {'ACT rollout video':<30} {path}")


def main(argv=None) -> int:
    defaults = QuickstartConfig()
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("runs/quickstart"),
                        help="output folder (default: %(default)s)")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an earlier quickstart's output in --out (only a folder holding its "
                             "quickstart.json or dataset/)")
    parser.add_argument("--episodes", type=int, default=defaults.episodes, help="demonstrations (default: %(default)s)")
    parser.add_argument("--steps", type=int, default=defaults.steps, help="ACT updates (default: %(default)s)")
    parser.add_argument("--batch-size", type=int, default=defaults.batch_size, help="default: %(default)s")
    parser.add_argument("--lr", type=float, default=defaults.lr, help="AdamW learning rate (default: %(default)s)")
    parser.add_argument("--eval-episodes", type=int, default=defaults.eval_episodes,
                        help="evaluation episodes per policy (default: %(default)s)")
    parser.add_argument("--eval-batch-size", type=int, default=defaults.eval_batch_size,
                        help="worlds per ACT evaluation rollout (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=defaults.seed, help="default: %(default)s")
    parser.add_argument("--quiet", action="store_true", help="only the final report")
    args = parser.parse_args(argv)

    try:
        config = dataclasses.replace(defaults, episodes=args.episodes, steps=args.steps, batch_size=args.batch_size,
                                     lr=args.lr, eval_episodes=args.eval_episodes,
                                     eval_batch_size=args.eval_batch_size, seed=args.seed)
    except ValueError as err:
        parser.error(str(err))
    out_dir = args.out
    if out_dir.exists() and any(out_dir.iterdir()):
        if not args.overwrite:
            sys.exit(f"quickstart: {out_dir} is not empty; pass --overwrite to replace an earlier quickstart run "
                     f"there, or choose another --out")
        if not (out_dir / REPORT_FILE).exists() and not (out_dir / "dataset").exists():
            sys.exit(f"quickstart: {out_dir} holds no earlier quickstart output ({REPORT_FILE} or dataset/); "
                     f"refusing to delete it")
        shutil.rmtree(out_dir)
    report = run_quickstart(config, out_dir, progress=not args.quiet)
    print_report(report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
