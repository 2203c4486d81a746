"""The ``jaxact`` command: ``collect`` sim demonstrations, ``train`` ACT or BC on a dataset, ``eval`` in the sim.

    jaxact collect datasets/sim --episodes 50
    jaxact train datasets/sim runs/act --model act --steps 20000
    jaxact eval runs/act --condition lighting --episodes 100 --out runs/act/eval_lighting
    jaxact eval expert --episodes 100
    jaxact calibrate --port /dev/ttyACM0 --follower --id my_follower
    jaxact record datasets/pick --leader-port /dev/ttyACM1 --port /dev/ttyACM0 --camera top=/dev/video0 \
        --camera wrist=/dev/video2 --task "Put the red cube in the bowl" --episodes 50
    jaxact export runs/act bundles/act && jaxact run bundles/act --port /dev/ttyACM0 --camera top=/dev/video0 ...

Each subcommand parses its arguments and calls the library: ``jaxact.sim.collect``,
``jaxact.models.pipeline.train_policy``, ``jaxact.models.pipeline.load_policy`` + ``jaxact.sim.evaluate``; the
hardware ones ``jaxact.hw.so101`` (calibrate), ``jaxact.hw.record`` (teleop, record, replay),
``jaxact.hw.export`` (export) and ``jaxact.hw.loop.run_policy`` (run).
Units are LeRobot's throughout (joint positions in degrees, gripper 0-100); sizes are pixels (height x width).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import re
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from jaxact.features import CAMERA_TOP, CAMERA_WRIST

__all__ = ["main", "build_parser", "parse_size", "parse_assignments", "format_rate_table", "env_config_for_policy"]

EXPERT = "expert"
SUBTASKS = ("pick", "place", "full")
# jaxact.models.registry.model_types(), spelled out so that building the parser imports no model
TRAIN_MODELS = ("act", "bc", "small_cnn")
PHYSICS_HELP = ("physics engine: mujoco (C MuJoCo on the host), mjx (MJX in the jitted program) or auto (mujoco on a "
                "CPU backend, mjx on a GPU)")


# --------------------------------------------------------------------------------------------- parsing helpers
def parse_size(text: str) -> tuple[int, int]:
    """'72x96' -> (72, 96): (height, width) in pixels."""
    parts = text.lower().split("x")
    try:
        height, width = (int(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected HEIGHTxWIDTH in pixels such as 72x96, got {text!r}") from None
    if height < 1 or width < 1:
        raise argparse.ArgumentTypeError(f"expected positive HEIGHTxWIDTH, got {text!r}")
    return height, width


def parse_split(text: str) -> tuple[float, ...]:
    """'0.8,0.2,0' (fractions summing to 1) or '40,5,5' (episode counts) -> a 3-tuple."""
    parts = [p.strip() for p in text.split(",")]
    if len(parts) != 3:
        raise argparse.ArgumentTypeError(f"expected TRAIN,VAL,TEST such as 0.8,0.2,0 or 40,5,5, got {text!r}")
    try:
        if all(p.isdigit() for p in parts):
            return tuple(int(p) for p in parts)
        return tuple(float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected three numbers TRAIN,VAL,TEST, got {text!r}") from None


def parse_assignments(items: Sequence[str], what: str) -> dict[str, Any]:
    """['dim_model=128', 'pre_norm=true'] -> {'dim_model': 128, 'pre_norm': True}; values are JSON, else strings."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise SystemExit(f"jaxact: {what} expects FIELD=VALUE, got {item!r}")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
        if isinstance(out[key], list):
            out[key] = tuple(tuple(v) if isinstance(v, list) else v for v in out[key])
    return out


def format_rate_table(results: Mapping[str, Any]) -> str:
    """Rows policy x (pick, place, full): rate and Wilson 95% interval, from ``{name: EvalResult}``; then the
    actions the env could not take as given, over all episodes: non-finite ones (held) and out-of-range ones
    (clipped)."""
    name_width = max(8, *(len(n) for n in results))
    header = (f"{'policy':<{name_width}}  {'episodes':>8}  " + "  ".join(f"{s + ' (95% CI)':>24}" for s in SUBTASKS)
              + f"  {'non-finite':>10}  {'clipped':>8}")
    lines = [header, "-" * len(header)]
    for name, result in results.items():
        cells = []
        for subtask in SUBTASKS:
            entry = result[subtask]
            lo, hi = entry["ci95"]
            cells.append(f"{100 * entry['rate']:5.1f}% [{100 * lo:5.1f}, {100 * hi:5.1f}]".rjust(24))
        counts = [result["summary"].get(key, "-") for key in ("nonfinite_actions", "clipped_actions")]
        lines.append(f"{name:<{name_width}}  {result['pick']['episodes']:>8}  " + "  ".join(cells)
                     + f"  {counts[0]:>10}  {counts[1]:>8}")
    return "\n".join(lines)


def env_config_for_policy(policy, base=None, image_size: tuple[int, int] | None = None):
    """The ``EnvConfig`` to evaluate ``policy`` in: ``image_size`` for both cameras if given, else the sizes the
    policy's model was trained at (``jaxact.models.registry.camera_sizes``: ACT's and the small CNN's; BC resizes
    inside the model and takes any size), else ``base``'s."""
    from jaxact.sim.env import EnvConfig

    base = base or EnvConfig()
    if image_size is not None:
        return dataclasses.replace(base, top_size_hw=tuple(image_size), wrist_size_hw=tuple(image_size))
    model_type, config = getattr(policy, "model_type", None), getattr(policy, "model_config", None)
    if model_type is None or config is None:  # the scripted expert, a random policy
        return base
    from jaxact.models.registry import camera_sizes

    trained = camera_sizes(model_type, config)
    sizes = {field: trained[key] for key, field in ((CAMERA_TOP, "top_size_hw"), (CAMERA_WRIST, "wrist_size_hw"))
             if key in trained}
    return dataclasses.replace(base, **sizes)


class _Parser(argparse.ArgumentParser):
    """argparse that reads ``--lr -1e-3`` as a value: any negative number, scientific notation included
    (argparse's own pattern misses ``-1e-3`` and takes it for an option). Subcommand parsers are made of this
    class too (``add_subparsers`` uses the parent's class)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._negative_number_matcher = re.compile(r"^-(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?$")


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Appends "(default: ...)" unless the help already states the default or there is none to state."""

    def _get_help_string(self, action):
        text = action.help or ""
        default = action.default
        if ("default" in text or "preset" in text or default is None or default is False or default == []
                or default is argparse.SUPPRESS or not action.option_strings):
            return text
        return text + " (default: %(default)s)"


# ------------------------------------------------------------------------------------------------ commands
def _cmd_collect(args: argparse.Namespace) -> int:
    from jaxact.sim import EnvConfig, collect

    env = EnvConfig(control_hz=args.control_hz, episode_steps=args.episode_steps,
                    top_size_hw=args.top_size or args.image_size, wrist_size_hw=args.wrist_size or args.image_size,
                    physics=args.physics)
    summary = collect(args.episodes, args.out_dir, condition=args.condition, seed=args.seed,
                      batch_size=args.batch_size, env_config=env, task=args.task, video_codec=args.codec,
                      keep_failed=args.keep_failed, max_attempts=args.max_attempts, verbose=not args.quiet)
    print(json.dumps(summary, indent=2, default=str))
    return 0


def _cmd_train(args: argparse.Namespace) -> int:
    from jaxact.models.pipeline import train_policy
    from jaxact.models.registry import train_preset
    from jaxact.models.weights import resolve_backbone_weights

    model_overrides = parse_assignments(args.model_set, "--model-set")
    for name in ("chunk_size", "n_action_steps", "dim_model"):
        value = getattr(args, name)
        if value is not None:
            model_overrides[name] = value
    train_overrides = parse_assignments(args.train_set, "--train-set")
    for name in ("steps", "batch_size", "lr", "backbone_lr", "seed", "eval_every", "save_every", "log_every"):
        value = getattr(args, name)
        if value is not None:
            train_overrides[name] = value
    if args.lr is not None and args.backbone_lr is None:
        train_overrides["backbone_lr"] = args.lr
    preset = train_preset(args.model)
    train_config = preset(**train_overrides)
    trained = train_policy(args.dataset, args.run_dir, model_type=args.model, model_overrides=model_overrides,
                           train_config=train_config, split=args.split, split_seed=args.split_seed,
                           image_size=args.image_size,
                           backbone_weights=resolve_backbone_weights(args.backbone_weights),
                           resume=args.resume_step if args.resume_step is not None else args.resume,
                           progress=not args.quiet)
    print(json.dumps(trained.summary(), indent=2))
    return 0


def _cmd_eval(args: argparse.Namespace) -> int:
    from jaxact.sim import EnvConfig, ScriptedExpert, evaluate

    if args.policy == EXPERT:
        base = EnvConfig(episode_steps=args.episode_steps, physics=args.physics)
        if args.control_hz is not None:
            base = dataclasses.replace(base, control_hz=args.control_hz)
        policy = ScriptedExpert(control_hz=base.control_hz)
        env = env_config_for_policy(policy, base, args.image_size)
        if not (args.out and args.videos):
            env = dataclasses.replace(env, render=False)  # the expert reads the simulator truth, not images
    else:
        from jaxact.models.pipeline import load_policy
        from jaxact.models.policy import Execution

        policy = load_policy(args.policy)
        # Default: the rate the policy was trained at (its dataset's fps), else the env's default.
        control_hz = args.control_hz if args.control_hz is not None else policy.control_hz
        base = EnvConfig(episode_steps=args.episode_steps, physics=args.physics)
        if control_hz is not None:
            base = dataclasses.replace(base, control_hz=control_hz)
        if args.n_action_steps is not None or args.temporal_ensemble_coeff is not None or args.ema_alpha is not None:
            saved, ensemble = policy.execution, args.temporal_ensemble_coeff
            policy = policy.with_execution(Execution(
                n_action_steps=1 if ensemble is not None else (args.n_action_steps or saved.n_action_steps),
                temporal_ensemble_coeff=ensemble,
                ema_alpha=args.ema_alpha if args.ema_alpha is not None else saved.ema_alpha))
        env = env_config_for_policy(policy, base, args.image_size)
    result = evaluate(policy, condition=args.condition, num_episodes=args.episodes, seed=args.seed,
                      batch_size=args.batch_size, env_config=env, out_dir=args.out, num_videos=args.videos,
                      allow_control_hz_mismatch=args.allow_control_hz_mismatch, verbose=not args.quiet)
    if args.table:
        print(result.table())
    print(format_rate_table({args.policy: result}))
    for path in [*result.files.values(), *result.video_paths]:
        print(f"wrote {path}")
    return 0


# --------------------------------------------------------------------------------------------------- parser
def build_parser() -> argparse.ArgumentParser:
    from jaxact.sim.collect import DEFAULT_TASK
    from jaxact.sim.env import CONDITIONS, PHYSICS, EnvConfig

    env_defaults = EnvConfig()
    default_size = "x".join(map(str, env_defaults.top_size_hw))
    parser = _Parser(
        prog="jaxact", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    commands = parser.add_subparsers(dest="command", required=True,
                                     metavar="{collect,train,eval,calibrate,teleop,record,replay,export,run}")
    fmt = _HelpFormatter

    collect = commands.add_parser(
        "collect", formatter_class=fmt, help="scripted sim demonstrations -> a LeRobotDataset v3.0 folder",
        description="Roll the scripted expert out in the SO-101 scene (batched) and write the episodes it "
                    "completed as a new LeRobotDataset v3.0 (cameras observation.images.top/wrist as video, "
                    "observation.state and action in degrees / gripper 0-100, fps = control rate).")
    collect.add_argument("out_dir", type=Path, help="new dataset folder (must not exist)")
    collect.add_argument("--episodes", type=int, default=50, help="episodes to write")
    collect.add_argument("--condition", choices=CONDITIONS, default="in_distribution", help="scene randomisation")
    collect.add_argument("--seed", type=int, default=0, help="episode i starts from fold_in(PRNGKey(seed), i)")
    collect.add_argument("--batch-size", type=int, default=None,
                         help="worlds simulated at once (default min(16, episodes))")
    collect.add_argument("--image-size", type=parse_size, default=default_size,
                         help="both cameras, HEIGHTxWIDTH pixels")
    collect.add_argument("--top-size", type=parse_size, default=None,
                         help="top camera HEIGHTxWIDTH (overrides --image-size)")
    collect.add_argument("--wrist-size", type=parse_size, default=None,
                         help="wrist camera HEIGHTxWIDTH (overrides --image-size)")
    collect.add_argument("--episode-steps", type=int, default=env_defaults.episode_steps,
                         help="control steps per episode (at --control-hz)")
    collect.add_argument("--control-hz", type=float, default=env_defaults.control_hz,
                         help="control and dataset rate in Hz")
    collect.add_argument("--physics", choices=PHYSICS, default=env_defaults.physics, help=PHYSICS_HELP)
    collect.add_argument("--task", default=DEFAULT_TASK, help="task string stored with every frame")
    collect.add_argument("--codec", default="libsvtav1", choices=("libsvtav1", "h264"), help="video codec")
    collect.add_argument("--keep-failed", action="store_true", help="also write episodes the expert did not complete")
    collect.add_argument("--max-attempts", type=int, default=None,
                         help="episodes to try at most (default 2 x episodes + batch size)")
    collect.add_argument("--quiet", action="store_true", help="no progress lines")
    collect.set_defaults(run=_cmd_collect)

    train = commands.add_parser(
        "train", formatter_class=fmt, help="train ACT, BC or the small CNN on any LeRobotDataset folder",
        description="Train ACT (LeRobot 0.6.1's model and AdamW preset) or the study's BC on a LeRobotDataset "
                    "(v3.0 or v2.1) folder: split by whole episodes, normalisation statistics from the training "
                    "episodes, orbax checkpoints, metrics.jsonl and loss.png in RUN_DIR, the best checkpoint's "
                    "policy (by validation MAE in degrees / gripper units) in RUN_DIR/policy. Defaults not shown "
                    "here are the presets': ACT lr 1e-5, batch 8, 100k steps; BC Adam lr 1e-5, batch 32, early "
                    "stopping.")
    train.add_argument("dataset", type=Path, help="LeRobotDataset folder (holds meta/info.json)")
    train.add_argument("run_dir", type=Path,
                       help="output folder (refused if it holds checkpoints, unless --resume or --resume-step)")
    train.add_argument("--model", choices=TRAIN_MODELS, default="act",
                       help="policy type, trained with its TrainConfig (act_study, bc_study, small_cnn_cpu) "
                            "(default: %(default)s)")
    train.add_argument("--steps", type=int, default=None, help="optimizer updates (preset: ACT 100000, BC 50000, small CNN 5000)")
    train.add_argument("--batch-size", type=int, default=None, help="samples per update (preset: ACT 8, BC 32, small CNN 32)")
    train.add_argument("--lr", type=float, default=None,
                       help="learning rate (preset 1e-5; also the backbone's unless --backbone-lr)")
    train.add_argument("--backbone-lr", type=float, default=None, help="learning rate of the ResNet-18 backbone")
    train.add_argument("--seed", type=int, default=None, help="init / dropout / VAE noise seed (preset 1000)")
    train.add_argument("--eval-every", type=int, default=None, help="validate every N steps (preset: ACT 5000, BC 500, small CNN 1000)")
    train.add_argument("--save-every", type=int, default=None,
                       help="checkpoint every N steps (preset: ACT 20000, BC 500, small CNN 5000)")
    train.add_argument("--log-every", type=int, default=None,
                       help="write train metrics every N steps (preset: ACT 200, BC 100, small CNN 100)")
    train.add_argument("--chunk-size", type=int, default=None,
                       help="actions predicted per call (ACT default 100, BC 1)")
    train.add_argument("--n-action-steps", type=int, default=None,
                       help="actions executed per chunk (default: chunk size)")
    train.add_argument("--dim-model", type=int, default=None, help="ACT transformer width (default 512)")
    train.add_argument("--image-size", type=parse_size, default=None,
                       help="resize frames to HEIGHTxWIDTH pixels for training (default: native size)")
    train.add_argument("--split", type=parse_split, default="0.8,0.2,0",
                       help="TRAIN,VAL,TEST fractions (sum 1) or episode counts")
    train.add_argument("--split-seed", type=int, default=0, help="seed of the episode split and the sample order")
    train.add_argument("--backbone-weights", default=None,
                       help="ResNet-18 start: 'imagenet' (torchvision's resnet18-f37072fd.pth, downloaded once into "
                            "$JAXACT_CACHE or ~/.cache/jaxact/weights, SHA-256 checked), a URL, or a local "
                            "torchvision .pth/.safetensors (default: random init)")
    train.add_argument("--model-set", action="append", default=[], metavar="FIELD=VALUE",
                       help="any ACTConfig / BCConfig / SmallCNNConfig field, e.g. n_encoder_layers=2 (JSON values; "
                            "repeatable)")
    train.add_argument("--train-set", action="append", default=[], metavar="FIELD=VALUE",
                       help="any TrainConfig field, e.g. compute_dtype=bfloat16 (JSON values; repeatable)")
    train.add_argument("--resume", action="store_true",
                       help="continue the run in RUN_DIR exactly where its newest intact checkpoint stopped (a "
                            "newer corrupt one is named, moved aside to STEP.corrupt and skipped)")
    train.add_argument("--resume-step", type=int, default=None, metavar="N",
                       help="continue the run in RUN_DIR from its checkpoint of step N (newer steps are moved aside "
                            "to STEP.superseded, never deleted)")
    train.add_argument("--quiet", action="store_true", help="no progress bar")
    train.set_defaults(run=_cmd_train)

    evaluate = commands.add_parser(
        "eval", formatter_class=fmt, help="batch sim evaluation of a checkpoint, an exported policy or the expert",
        description="Evaluate a policy in the SO-101 sim, all worlds of a batch in one jitted rollout: "
                    "pick / place / full success rates with Wilson 95% intervals, the per-episode table, and "
                    "with --out summary.json, episodes.csv and mp4s of the first episodes.")
    evaluate.add_argument("policy", help="'expert' (the scripted expert), a training run folder (its policy/ or "
                                         "best checkpoint), a saved policy folder, or a LeRobot "
                                         "pretrained_model folder")
    evaluate.add_argument("--condition", choices=CONDITIONS, default="in_distribution", help="scene randomisation")
    evaluate.add_argument("--episodes", type=int, default=50, help="episodes to roll out")
    evaluate.add_argument("--seed", type=int, default=1, help="episode i starts from fold_in(PRNGKey(seed), i)")
    evaluate.add_argument("--batch-size", type=int, default=None, help="worlds per rollout (default min(64, episodes))")
    evaluate.add_argument("--episode-steps", type=int, default=env_defaults.episode_steps,
                          help="control steps per episode")
    evaluate.add_argument("--control-hz", type=float, default=None,
                          help="control rate in Hz (default: the rate the policy was trained at, its dataset's fps; "
                               f"the expert and policies that do not record one: {env_defaults.control_hz:g})")
    evaluate.add_argument("--allow-control-hz-mismatch", action="store_true",
                          help="evaluate at a --control-hz other than the policy's training rate (refused otherwise)")
    evaluate.add_argument("--image-size", type=parse_size, default=None,
                          help=f"camera HEIGHTxWIDTH pixels (default: ACT's training size, else {default_size})")
    evaluate.add_argument("--physics", choices=PHYSICS, default=env_defaults.physics, help=PHYSICS_HELP)
    evaluate.add_argument("--n-action-steps", type=int, default=None, help="override the policy's actions per chunk")
    evaluate.add_argument("--temporal-ensemble-coeff", type=float, default=None,
                          help="ACT's temporal ensembling with this coefficient, predicting every step (the paper: "
                               "0.01)")
    evaluate.add_argument("--ema-alpha", type=float, default=None,
                          help="EMA smoothing of executed actions, a = alpha * new + (1 - alpha) * previous (BC: 0.5)")
    evaluate.add_argument("--out", type=Path, default=None, help="folder for summary.json, episodes.csv and videos")
    evaluate.add_argument("--videos", type=int, default=2, help="episodes written as mp4 (with --out)")
    evaluate.add_argument("--table", action="store_true", help="also print the per-episode table")
    evaluate.add_argument("--quiet", action="store_true", help="no progress lines")
    evaluate.set_defaults(run=_cmd_eval)
    _add_hw_commands(commands, fmt)
    return parser


# -------------------------------------------------------------------------------------- hardware commands
def parse_camera(text: str) -> tuple[str, str]:
    """'top=/dev/video0' -> ('top', '/dev/video0'); the source is a V4L2 device (or its index), a URL or a file."""
    name, sep, source = text.partition("=")
    if not sep or not name or not source:
        raise argparse.ArgumentTypeError(f"expected NAME=SOURCE such as top=/dev/video0, got {text!r}")
    return name, source


def parse_image_size(text: str) -> tuple[str, tuple[int, int]]:
    """'top=480x640' -> ('observation.images.top', (480, 640))."""
    from jaxact.features import IMAGE_PREFIX

    name, sep, size = text.partition("=")
    if not sep or not name:
        raise argparse.ArgumentTypeError(f"expected CAMERA=HEIGHTxWIDTH such as top=480x640, got {text!r}")
    return (name if name.startswith(IMAGE_PREFIX) else IMAGE_PREFIX + name), parse_size(size)


def _arm_config(port: str, calibration: Path | None, arm_id: str, args: argparse.Namespace, *, leader: bool):
    """An ArmConfig: ``calibration`` (a LeRobot JSON file) gives the folder and the id (its stem)."""
    from jaxact.hw.so101 import ArmConfig

    calibration_dir = None
    if calibration is not None:
        calibration_dir, arm_id = str(calibration.expanduser().parent), calibration.stem
    extra = {} if leader else {"max_relative_target": args.max_relative_target}
    margin = getattr(args, "latency_margin", None)
    if margin is not None:
        extra["latency_margin_s"] = margin
    return ArmConfig(port=port, arm_id=arm_id, calibration_dir=calibration_dir, **extra)


def _follower(args: argparse.Namespace):
    from jaxact.hw.so101 import SO101Follower

    return SO101Follower(_arm_config(args.port, args.calibration, args.id, args, leader=False))


def _leader(args: argparse.Namespace):
    from jaxact.hw.so101 import SO101Leader

    return SO101Leader(_arm_config(args.leader_port, args.leader_calibration, args.leader_id, args, leader=True))


def _camera_configs(args: argparse.Namespace, sizes: Mapping[str, tuple[int, int]] | None = None):
    """{name: CameraConfig} from --camera NAME=SOURCE; ``sizes`` ({name: (H, W)}) overrides --camera-size."""
    from jaxact.hw.camera import CameraConfig

    configs = {}
    for name, source in args.camera:
        if name in configs:
            raise SystemExit(f"jaxact: --camera {name}= given twice")
        size = (sizes or {}).get(name, getattr(args, "camera_size", None))
        configs[name] = CameraConfig(source, size_hw=size, fps=args.camera_fps,
                                     capture_size_hw=args.capture_size, input_format=args.camera_format)
    return configs


def _print_json(payload) -> None:
    print(json.dumps(payload, indent=2, default=str))


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from jaxact.hw.so101 import SO101Follower, SO101Leader

    config = _arm_config(args.port, args.calibration, args.id or ("leader" if args.leader else "follower"), args,
                         leader=args.leader)
    arm = (SO101Leader if args.leader else SO101Follower)(config)
    try:
        if arm.calibration_path.is_file():
            arm.connect()
            arm.calibrate()
        else:
            arm.connect(calibrate=True)
    finally:
        arm.disconnect()
    print(f"wrote {arm.calibration_path}")
    return 0


def _cmd_teleop(args: argparse.Namespace) -> int:
    from jaxact.hw.loop import safe_stop
    from jaxact.hw.record import teleop

    leader, follower = _leader(args), _follower(args)
    try:
        leader.connect()
        follower.connect()
    except BaseException:
        safe_stop(follower, leader)
        raise
    print("teleoperating: Ctrl-C stops (torque off)", file=sys.stderr)
    _print_json(teleop(leader, follower, fps=args.fps, duration_s=args.duration))
    return 0


def _keyboard_events(events) -> None:
    """Enter: end the episode (or the reset); r Enter: re-record it; q Enter: save it and stop."""
    import threading

    def read_keys():
        for line in sys.stdin:
            key = line.strip().lower()
            if key == "q":
                events.stop_recording.set()
                return
            (events.rerecord_episode if key == "r" else events.end_episode).set()

    if sys.stdin is not None and sys.stdin.isatty():
        threading.Thread(target=read_keys, name="record-keys", daemon=True).start()
        print("keys: Enter ends the episode or the reset, r Enter re-records the episode, q Enter saves it and "
              "stops", file=sys.stderr)


def _cmd_record(args: argparse.Namespace) -> int:
    from jaxact.hw.camera import open_cameras
    from jaxact.hw.loop import safe_stop
    from jaxact.hw.record import RecordConfig, RecordEvents, record

    config = RecordConfig(task=args.task, fps=args.fps, episodes=args.episodes, episode_time_s=args.episode_time,
                          reset_time_s=args.reset_time, video_codec=args.codec, resume=args.resume,
                          keep_partial_episode=not args.discard_partial)
    if not args.camera:
        raise SystemExit("jaxact record: give at least one --camera NAME=SOURCE")
    events = RecordEvents()
    leader, follower, cameras = _leader(args), _follower(args), {}
    try:
        leader.connect()
        follower.connect()
        cameras = open_cameras(_camera_configs(args))
    except BaseException:
        safe_stop(follower, leader)
        for camera in cameras.values():
            camera.close()
        raise
    _keyboard_events(events)
    try:
        result = record(leader, follower, cameras, args.dataset, config, events=events,
                        on_phase=lambda phase, index: print(f"{phase} episode {index}", file=sys.stderr))
    finally:
        for camera in cameras.values():
            camera.close()
    _print_json({"root": str(result.root), "episodes_saved": result.episode_indices,
                 "discarded": result.discarded, "episodes": result.episode_summaries})
    return 0


def _cmd_replay(args: argparse.Namespace) -> int:
    from jaxact.hw.record import replay

    follower = _follower(args)
    try:
        follower.connect()
    except BaseException:
        follower.disconnect()
        raise
    _print_json(replay(follower, args.dataset, args.episode, fps=args.fps).summary)
    return 0


def _load_any_policy(path: Path):
    """A bundle folder (bundle.json) -> ExportedPolicy; anything else -> models.pipeline.load_policy."""
    from jaxact.hw.export import BUNDLE_FILE, load_policy as load_bundle

    if (path / BUNDLE_FILE).is_file():
        return load_bundle(path)
    from jaxact.models.pipeline import load_policy

    return load_policy(path)


def _cmd_export(args: argparse.Namespace) -> int:
    from jaxact.hw.export import export_policy
    from jaxact.models.pipeline import load_policy

    platforms = tuple(p.strip() for p in args.platforms.split(",")) if args.platforms else None
    path = export_policy(load_policy(args.policy), args.out_dir, control_hz=args.control_hz,
                         image_sizes=dict(args.image_size) or None, platforms=platforms, overwrite=args.overwrite)
    print(f"wrote {path}")
    return 0


def _cmd_run(args: argparse.Namespace) -> int:
    from jaxact.features import camera_name
    from jaxact.hw.camera import open_cameras
    from jaxact.hw.export import ExportedPolicy, policy_parts
    from jaxact.hw.loop import RunConfig, run_policy

    policy = _load_any_policy(args.policy)
    if not args.camera:
        raise SystemExit("jaxact run: give a --camera NAME=SOURCE for each camera the policy reads")
    if isinstance(policy, ExportedPolicy):
        image_sizes = policy.image_sizes
    else:  # run_policy exports it to a temporary bundle for its inference process
        image_sizes = policy_parts(policy).image_sizes
    sizes = {camera_name(key): size for key, size in image_sizes.items()}
    follower = _follower(args)
    cameras = {}
    try:
        cameras = open_cameras(_camera_configs(args, sizes))  # before the arm: a camera that fails moves nothing
        follower.connect()
        result = run_policy(follower, cameras, policy, hz=args.hz, duration_s=args.duration,
                            config=RunConfig(inference=args.inference), log_path=args.log)
    finally:
        follower.disconnect()
        for camera in cameras.values():
            camera.close()
    _print_json(result.summary)
    return 0


def _add_arm_options(parser: argparse.ArgumentParser, *, leader: bool = False, follower: bool = True) -> None:
    if follower:
        parser.add_argument("--port", "--follower-port", dest="port", required=True,
                            help="serial port of the follower arm's Feetech bus, e.g. /dev/ttyACM0")
        parser.add_argument("--calibration", "--follower-calibration", dest="calibration", type=Path, default=None,
                            help="the follower's LeRobot calibration JSON (default: LeRobot's calibration folder, "
                                 "robots/so_follower/<--id>.json)")
        parser.add_argument("--id", "--follower-id", dest="id", default="follower",
                            help="the follower's id: its calibration file's name without .json")
        parser.add_argument("--max-relative-target", type=float, default=None,
                            help="largest goal - present step per tick, degrees (gripper: 0-100 units); default: "
                                 "no cap")
        parser.add_argument("--latency-margin", type=float, default=None,
                            help="seconds a servo reply may come after its wire time before the bus retries "
                                 "(default: the arm's, 0.02)")
    if leader:
        parser.add_argument("--leader-port", required=True, help="serial port of the leader arm, e.g. /dev/ttyACM1")
        parser.add_argument("--leader-calibration", type=Path, default=None,
                            help="the leader's LeRobot calibration JSON (default: LeRobot's calibration folder, "
                                 "teleoperators/so_leader/<--leader-id>.json)")
        parser.add_argument("--leader-id", default="leader",
                            help="the leader's id: its calibration file's name without .json")


def _add_camera_options(parser: argparse.ArgumentParser, *, size_help: str | None) -> None:
    parser.add_argument("--camera", type=parse_camera, action="append", default=[], metavar="NAME=SOURCE",
                        help="a camera: NAME (top, wrist, ...) = a V4L2 device (/dev/video0 or 0), a stream URL or a "
                             "video file (repeatable)")
    if size_help is not None:
        parser.add_argument("--camera-size", type=parse_size, default=None, metavar="HxW", help=size_help)
    parser.add_argument("--capture-size", type=parse_size, default=None, metavar="HxW",
                        help="V4L2: the frame size asked of the device (default: the camera size)")
    parser.add_argument("--camera-fps", type=float, default=None,
                        help="V4L2: frames per second asked of the device; file: playback rate (default: the "
                             "device's / the file's)")
    parser.add_argument("--camera-format", default=None,
                        help="V4L2 pixel format asked of the device, e.g. mjpeg (default: the driver's)")


def _add_hw_commands(commands, fmt) -> None:
    calibrate = commands.add_parser(
        "calibrate", formatter_class=fmt, help="calibrate an SO-101 arm (LeRobot's procedure and file)",
        description="LeRobot's calibration of an SO-101 arm: put it in the middle of its range, press Enter, move "
                    "every joint through its range, press Enter. Writes the servos and the LeRobot calibration "
                    "JSON (replacing an existing one).")
    calibrate.add_argument("--port", required=True, help="serial port of the arm's Feetech bus, e.g. /dev/ttyACM0")
    role = calibrate.add_mutually_exclusive_group()
    role.add_argument("--leader", action="store_true", help="a leader arm (teleoperator)")
    role.add_argument("--follower", action="store_true", help="a follower arm (the default)")
    calibrate.add_argument("--calibration", type=Path, default=None,
                           help="the calibration JSON to write (default: LeRobot's calibration folder)")
    calibrate.add_argument("--id", default=None, help="the arm's id (default: follower / leader)")
    calibrate.add_argument("--latency-margin", type=float, default=None,
                           help="seconds a servo reply may come after its wire time before the bus retries "
                                "(default: the arm's, 0.02)")
    calibrate.set_defaults(run=_cmd_calibrate, max_relative_target=None)

    teleop = commands.add_parser(
        "teleop", formatter_class=fmt, help="the follower follows the leader (no recording)",
        description="Teleoperate the follower from the leader at a fixed rate; Ctrl-C stops with torque off.")
    _add_arm_options(teleop, leader=True)
    teleop.add_argument("--fps", type=float, default=30.0, help="control rate in Hz")
    teleop.add_argument("--duration", type=float, default=None, help="seconds (default: until Ctrl-C)")
    teleop.set_defaults(run=_cmd_teleop)

    record = commands.add_parser(
        "record", formatter_class=fmt, help="teleoperated episodes -> a LeRobotDataset v3.0 folder",
        description="Record teleoperated episodes (leader -> follower) with the cameras into a LeRobotDataset "
                    "v3.0 folder, as lerobot-record does: each episode is followed by an unrecorded reset phase, "
                    "then saved. Keys (Enter after each): Enter ends the episode or the reset, r re-records the "
                    "episode, q saves it and stops. On any failure both arms stop (torque off) and the episode in "
                    "progress is saved with the frames recorded so far (unless --discard-partial).")
    record.add_argument("dataset", type=Path, help="dataset folder (new, or existing with --resume)")
    _add_arm_options(record, leader=True)
    _add_camera_options(record, size_help="recorded frame HEIGHTxWIDTH, pixels (default: the camera's own)")
    record.add_argument("--task", required=True, help="the task string stored with every frame")
    record.add_argument("--fps", type=int, default=30, help="control and dataset rate in Hz")
    record.add_argument("--episodes", type=int, default=50, help="episodes to record (added ones with --resume)")
    record.add_argument("--episode-time", type=float, default=60.0, help="seconds per episode")
    record.add_argument("--reset-time", type=float, default=60.0, help="seconds of reset between episodes")
    record.add_argument("--codec", default="libsvtav1", choices=("libsvtav1", "h264"), help="video codec")
    record.add_argument("--resume", action="store_true", help="add episodes to the existing dataset")
    record.add_argument("--discard-partial", action="store_true",
                        help="on a failure, drop the episode in progress instead of saving its frames")
    record.set_defaults(run=_cmd_record)

    replay = commands.add_parser(
        "replay", formatter_class=fmt, help="play a recorded episode back on the follower",
        description="Send a recorded episode's actions to the follower at the dataset's rate and report the "
                    "replayed-vs-recorded joint error (degrees; gripper 0-100 units).")
    replay.add_argument("dataset", type=Path, help="LeRobotDataset folder")
    replay.add_argument("--episode", type=int, default=0, help="episode_index to replay")
    replay.add_argument("--fps", type=float, default=None, help="replay rate in Hz (default: the dataset's)")
    _add_arm_options(replay)
    replay.set_defaults(run=_cmd_replay)

    export = commands.add_parser(
        "export", formatter_class=fmt, help="a policy -> a self-contained bundle folder for the robot",
        description="Export a saved policy, training run or LeRobot pretrained_model folder as a bundle "
                    "(params.safetensors, norm_stats.json, bundle.json and the jax.export'ed functions) that "
                    "`jaxact run` loads without the training code.")
    export.add_argument("policy", type=Path, help="a saved policy, training run or LeRobot pretrained_model folder")
    export.add_argument("out_dir", type=Path, help="the bundle folder to write")
    export.add_argument("--control-hz", type=float, default=None,
                        help="the rate the policy was trained at, Hz (default: the policy's, else 30)")
    export.add_argument("--image-size", type=parse_image_size, action="append", default=[],
                        metavar="CAMERA=HxW", help="a camera's input size in pixels (default: the model config's)")
    export.add_argument("--platforms", default=None, help="jax.export platforms, e.g. cpu,cuda (default: this one)")
    export.add_argument("--overwrite", action="store_true", help="replace an existing bundle")
    export.set_defaults(run=_cmd_export)

    run = commands.add_parser(
        "run", formatter_class=fmt, help="run a policy on the follower with the cameras, in real time",
        description="Run a policy bundle (or any saved policy) on the follower: a fixed-rate loop, chunk "
                    "inference in the background, the policy's queue / ensembling / EMA, a per-tick log. Always "
                    "ends with torque off; prints the timing summary (tick latency p50/p99 in ms, missed "
                    "deadlines).")
    run.add_argument("policy", type=Path, help="a bundle folder (jaxact export), saved policy or training run")
    _add_arm_options(run)
    _add_camera_options(run, size_help=None)  # cameras are opened at the policy's image sizes
    run.add_argument("--duration", type=float, default=30.0, help="seconds to run")
    run.add_argument("--hz", type=float, default=None, help="control rate in Hz (default: the policy's)")
    run.add_argument("--inference", choices=("async", "sync"), default="async",
                     help="async: chunks computed in the background while the previous one runs; sync: inside the "
                          "tick that needs them")
    run.add_argument("--log", type=Path, default=None, help="write the per-tick log here (JSON lines)")
    run.set_defaults(run=_cmd_run)
def _add_debug_flag(parser: argparse.ArgumentParser) -> None:
    """``--debug`` before or after the subcommand: show the traceback of an error instead of its message alone."""
    help_text = "on an error, raise it with its full traceback instead of printing its message"
    parser.add_argument("--debug", action="store_true", help=help_text)
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for subparser in dict.fromkeys(action.choices.values()):
                if "--debug" not in subparser._option_string_actions:
                    subparser.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help=help_text)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``jaxact`` console script; returns the exit status.

    An error raised by a command prints ``jaxact <command>: error: <message>`` and returns 1; with ``--debug`` it
    is raised with its traceback.
    """
    parser = build_parser()
    _add_debug_flag(parser)
    args = parser.parse_args(argv)
    if args.debug:
        return int(args.run(args) or 0)
    try:
        return int(args.run(args) or 0)
    except Exception as error:  # noqa: BLE001 - the message is the user's answer; --debug shows the traceback
        library_error = isinstance(error, (ValueError, OSError))  # bad input: DatasetError, PolicyError, ...
        message = str(error) if library_error else f"{type(error).__name__}: {error}"
        print(f"jaxact {args.command}: error: {message}\n(run with --debug for the traceback)", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
