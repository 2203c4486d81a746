"""Achieved rate and tick latency of an exported ACT in jaxact's real-time loop, against the servo emulator.

    python benchmarks/control_loop.py                         # ACT defaults, top + wrist 480x640, 30 Hz, 15 s
    python benchmarks/control_loop.py --duration 10 --image-size 240x320 --cameras top

What runs, as on the robot: the ACT (LeRobot's default config: dim 512, 4 encoder layers, chunk 100,
n_action_steps 100; random weights, which do not change the time) is exported to a bundle in a subprocess, then
loaded with ``jaxact.hw.load_policy`` in this process, which imports no training code; the follower is a
``SO101Follower`` on ``python -m jaxact.hw.emulator --timing`` in another process (replies after their wire
time at 1 Mbaud); each camera is a ``jaxact.hw.Camera`` decoding an H.264 file at its frame rate and resizing
it to the policy's size, as a V4L2 camera would be read. ``run_policy`` runs for ``--duration`` seconds.

``--lerobot-python PATH`` also runs LeRobot's own synchronous loop the same way: LeRobot's ``SO101Follower`` on
the same emulator, ``ACTPolicy`` with the same config (random weights; its normalisation processors left out),
``select_action`` inside the tick as ``lerobot-record`` does with a policy, ``send_action``, then a sleep for
the rest of the period (lerobot-record's pacing: a late tick delays the next, nothing is skipped), with the
frames decoded by PyAV in that process as here. Its latency is a tick's duration (start -> action sent); its row
says why it was skipped when that interpreter lacks lerobot, torch or PyAV.

Prints one JSON line: the configuration, the machine (CPUs, load), ``jaxact`` (achieved_hz, latency_ms_p50/p99,
missed_deadlines, inference_ms_p50, ...) and ``lerobot``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def parse_size(text: str) -> tuple[int, int]:
    height, width = (int(v) for v in text.lower().split("x"))
    return height, width


# --------------------------------------------------------------------------------------- export (subprocess)
def export_act(out: Path, cameras: list[str], size: tuple[int, int], dim_model: int, chunk_size: int,
               n_action_steps: int, hz: float) -> None:
    """An ACT with LeRobot's default layers and random weights, exported to ``out`` (runs in a subprocess)."""
    import jax
    import numpy as np

    from jaxact.features import ACTION, IMAGE_PREFIX, OBS_STATE
    from jaxact.hw import export_policy
    from jaxact.models import act, registry

    keys = tuple(IMAGE_PREFIX + name for name in cameras)
    config = act.ACTConfig(image_keys=keys, image_shapes=(size,) * len(keys), dim_model=dim_model,
                           chunk_size=chunk_size, n_action_steps=n_action_steps)
    shapes = jax.eval_shape(lambda: act.init(jax.random.key(0), config))
    param_shapes, constant_shapes = shapes["params"], shapes["constants"]
    rng = np.random.default_rng(0)
    params = jax.tree.map(lambda s: rng.normal(0, 0.02, s.shape).astype(s.dtype), param_shapes)

    def constant(path, s):  # FrozenBN: weight 1, bias 0, running mean 0, running var 1; other tables 0
        name = jax.tree_util.keystr(path)
        return np.ones(s.shape, s.dtype) if ("var" in name or "weight" in name or "scale" in name) \
            else np.zeros(s.shape, s.dtype)

    constants = jax.tree_util.tree_map_with_path(constant, constant_shapes)
    stats = {OBS_STATE: {"mean": np.zeros(6), "std": np.full(6, 30.0)},
             ACTION: {"mean": np.zeros(6), "std": np.full(6, 30.0)}}
    policy = registry.build_policy("act", config, {"params": params, "constants": constants},
                                   act.dataset_norm_stats(stats, config))
    export_policy(policy, out, control_hz=hz)


# ------------------------------------------------------------------------------------------- the setup
def write_video(path: Path, size: tuple[int, int], fps: int = 30, seconds: float = 2.0) -> Path:
    """A moving-gradient H.264 clip at ``size`` (what a camera would deliver)."""
    import av
    import numpy as np

    height, width = size
    y, x = np.mgrid[0:height, 0:width]
    with av.open(str(path), "w") as container:
        stream = container.add_stream("libx264", rate=fps, options={"crf": "23", "preset": "veryfast"})
        stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
        for i in range(int(fps * seconds)):
            image = np.stack([(x + 4 * i) % 256, (y + 2 * i) % 256, (x + y) % 256], axis=-1).astype(np.uint8)
            for packet in stream.encode(av.VideoFrame.from_ndarray(image, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return path


def write_calibration(directory: Path, arm_id: str) -> Path:
    from jaxact import so101

    calibration = {}
    for name in so101.JOINT_NAMES:
        full = name == so101.FULL_TURN_JOINT
        calibration[name] = so101.MotorCalibration(id=so101.MOTOR_IDS[name], drive_mode=0, homing_offset=0,
                                                   range_min=0 if full else 1000, range_max=4095 if full else 3000)
    return so101.save_calibration(so101.calibration_path(arm_id, leader=False, calibration_dir=directory),
                                  calibration)


class Emulator:
    """``python -m jaxact.hw.emulator --timing`` in its own process, at a symlinked port.

    It stands in for servos, which answer without the host's CPU: ``nice`` (negative: a higher priority, where
    the user may raise it) keeps its replies from waiting behind the policy's inference; 0 leaves it as is.
    """

    def __init__(self, link: Path, nice: int = 0):
        def raise_priority():
            try:
                os.nice(nice)
            except PermissionError:
                pass

        self.link = link
        self.process = subprocess.Popen([sys.executable, "-m", "jaxact.hw.emulator", "--ids", "1-6", "--timing",
                                         "--link", str(link)], cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)},
                                        stdout=subprocess.PIPE, text=True, preexec_fn=raise_priority if nice else None)
        line = self.process.stdout.readline()
        if not link.exists():
            raise RuntimeError(f"the emulator did not start: {line!r}")

    def close(self):
        self.process.terminate()
        self.process.wait(timeout=10)


# ----------------------------------------------------------------------------------------------- jaxact
def run_jaxact(bundle: Path, port: Path, calibration_dir: Path, video: Path, hz: float, duration_s: float,
               latency_margin_s: float) -> dict:
    from jaxact.features import camera_name
    from jaxact.hw import load_policy
    from jaxact.hw.camera import CameraConfig, open_cameras
    from jaxact.hw.loop import run_policy
    from jaxact.hw.so101 import ArmConfig, SO101Follower

    policy = load_policy(bundle)
    heavy = sorted(m for m in sys.modules if m.split(".")[0] in ("flax", "optax", "orbax")
                   or m.startswith("jaxact.models"))
    cameras = open_cameras({camera_name(key): CameraConfig(str(video), size_hw=size)
                            for key, size in policy.image_sizes.items()})
    try:
        arm = SO101Follower(ArmConfig(port=str(port), arm_id="bench", calibration_dir=str(calibration_dir),
                                      latency_margin_s=latency_margin_s)).connect()
        result = run_policy(arm, cameras, policy, hz=hz, duration_s=duration_s)
    finally:
        for camera in cameras.values():
            camera.close()
    keep = ("achieved_hz", "ticks", "latency_ms_p50", "latency_ms_p99", "latency_ms_max", "work_ms_p50",
            "work_ms_p99", "observe_ms_p50", "observe_ms_p99", "execute_ms_p50", "execute_ms_p99", "send_ms_p50",
            "send_ms_p99", "missed_deadlines", "skipped_ticks", "chunks", "late_chunks", "held_ticks",
            "inference_ms_p50", "inference_ms_max")
    return {**{k: result.summary[k] for k in keep}, "training_modules_loaded": heavy}


# ---------------------------------------------------------------------------------------------- lerobot
LEROBOT_LOOP = r'''
import json, sys, threading, time
import numpy as np
args = json.loads(sys.argv[1])
import av, torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.act.configuration_act import ACTConfig
from lerobot.policies.act.modeling_act import ACTPolicy
from lerobot.robots.so_follower import SO101Follower, SO101FollowerConfig
torch.set_num_threads(args["threads"]) if args["threads"] else None
h, w = args["size"]
features = {"observation.state": PolicyFeature(type=FeatureType.STATE, shape=(6,))}
for name in args["cameras"]:
    features[f"observation.images.{name}"] = PolicyFeature(type=FeatureType.VISUAL, shape=(3, h, w))
config = ACTConfig(input_features=features, output_features={"action": PolicyFeature(type=FeatureType.ACTION,
                   shape=(6,))}, dim_model=args["dim_model"], chunk_size=args["chunk_size"],
                   n_action_steps=args["n_action_steps"], pretrained_backbone_weights=None, device="cpu")
policy = ACTPolicy(config).eval()

latest = {}
def reader(name):  # the frames the cameras would deliver, decoded and resized as LeRobot's cameras return them
    while True:
        with av.open(args["video"]) as container:
            start = time.monotonic()
            for i, frame in enumerate(container.decode(video=0)):
                delay = start + i / 30 - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                latest[name] = frame.to_ndarray(format="rgb24", width=w, height=h)
for name in args["cameras"]:
    threading.Thread(target=reader, args=(name,), daemon=True).start()
from pathlib import Path
robot = SO101Follower(SO101FollowerConfig(port=args["port"], id="bench", calibration_dir=Path(args["calibration_dir"])))
robot.connect(calibrate=False)
period = 1 / args["hz"]
while len(latest) < len(args["cameras"]):
    time.sleep(0.01)
def observation():
    obs = robot.get_observation()
    batch = {"observation.state": torch.tensor([[obs[f"{j}.pos"] for j in robot.bus.motors]], dtype=torch.float32)}
    for name in args["cameras"]:
        batch[f"observation.images.{name}"] = torch.from_numpy(latest[name]).permute(2, 0, 1)[None].float() / 255
    return batch
with torch.inference_mode():
    policy.reset(); policy.select_action(observation()); policy.reset()  # warm-up
    latencies, missed, ticks = [], 0, 0
    start = time.perf_counter()
    while time.perf_counter() - start < args["duration_s"]:  # lerobot-record's pacing: each tick, then the rest
        tick_start = time.perf_counter()
        action = policy.select_action(observation())[0]
        robot.send_action({f"{j}.pos": float(a) for j, a in zip(robot.bus.motors, action)})
        elapsed = time.perf_counter() - tick_start
        latencies.append(elapsed)
        missed += elapsed > period
        ticks += 1
        if period - elapsed > 0:
            time.sleep(period - elapsed)
    span = time.perf_counter() - start
robot.disconnect()
lat = np.array(latencies) * 1e3
print(json.dumps({"achieved_hz": round(ticks / span, 3), "ticks": ticks, "latency_ms_p50": round(float(np.percentile(lat, 50)), 3),
                  "latency_ms_p99": round(float(np.percentile(lat, 99)), 3), "latency_ms_max": round(float(lat.max()), 3),
                  "missed_deadlines": int(missed), "torch": torch.__version__}))
'''


def run_lerobot(python: str, port: Path, calibration_dir: Path, video: Path, args) -> dict:
    probe = subprocess.run([python, "-c", "import lerobot, torch, av; "
                            "from lerobot.policies.act.modeling_act import ACTPolicy; "
                            "from lerobot.robots.so_follower import SO101Follower"],
                           capture_output=True, text=True, timeout=300)
    if probe.returncode != 0:
        return {"skipped": f"{python} cannot run LeRobot's loop: {probe.stderr.strip().splitlines()[-1]}"}
    payload = {"port": str(port), "calibration_dir": str(calibration_dir), "video": str(video), "hz": args.hz,
               "duration_s": args.duration, "size": list(args.image_size), "cameras": args.cameras,
               "dim_model": args.dim_model, "chunk_size": args.chunk_size, "n_action_steps": args.n_action_steps,
               "threads": args.lerobot_threads}
    done = subprocess.run([python, "-c", LEROBOT_LOOP, json.dumps(payload)], capture_output=True, text=True,
                          timeout=args.duration * 20 + 600)
    if done.returncode != 0:
        return {"skipped": f"LeRobot's loop failed: {done.stderr.strip().splitlines()[-1] if done.stderr else ''}"}
    return json.loads(done.stdout.strip().splitlines()[-1])


# ------------------------------------------------------------------------------------------------- main
def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--hz", type=float, default=30.0, help="control rate (Hz)")
    parser.add_argument("--duration", type=float, default=15.0, help="seconds of loop per run")
    parser.add_argument("--image-size", type=parse_size, default=(480, 640), help="HEIGHTxWIDTH of every camera")
    parser.add_argument("--cameras", type=lambda s: s.split(","), default=["top", "wrist"], help="camera names")
    parser.add_argument("--dim-model", type=int, default=512, help="ACT width (LeRobot's default 512)")
    parser.add_argument("--chunk-size", type=int, default=100, help="ACT chunk (LeRobot's default 100)")
    parser.add_argument("--n-action-steps", type=int, default=100, help="actions per chunk (LeRobot's 100)")
    parser.add_argument("--bundle", type=Path, default=None, help="an exported bundle to run instead")
    parser.add_argument("--lerobot-python", default=None, help="a Python with lerobot 0.6 + torch + PyAV")
    parser.add_argument("--lerobot-threads", type=int, default=None, help="torch.set_num_threads for LeRobot")
    parser.add_argument("--latency-margin", type=float, default=0.02,
                        help="the bus's reply margin in seconds (ArmConfig.latency_margin_s; the emulator is a process "
                             "that needs the CPU to answer, a servo does not)")
    parser.add_argument("--emulator-nice", type=int, default=-10,
                        help="nice increment of the emulator process (servos need no host CPU; negative needs root)")
    parser.add_argument("--export-only", type=Path, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.export_only is not None:
        export_act(args.export_only, args.cameras, args.image_size, args.dim_model, args.chunk_size,
                   args.n_action_steps, args.hz)
        return 0

    with tempfile.TemporaryDirectory(prefix="control_loop_") as tmp:
        tmp = Path(tmp)
        bundle = args.bundle
        export_s = None
        if bundle is None:
            bundle, start = tmp / "bundle", time.perf_counter()
            subprocess.run([sys.executable, __file__, "--export-only", str(bundle), "--image-size",
                            "x".join(map(str, args.image_size)), "--cameras", ",".join(args.cameras),
                            "--dim-model", str(args.dim_model), "--chunk-size", str(args.chunk_size),
                            "--n-action-steps", str(args.n_action_steps), "--hz", str(args.hz)],
                           check=True, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)})
            export_s = round(time.perf_counter() - start, 1)
        video = write_video(tmp / "camera.mp4", args.image_size)
        write_calibration(tmp, "bench")
        emulator = Emulator(tmp / "so101", nice=args.emulator_nice)
        try:
            jaxact_row = run_jaxact(bundle, tmp / "so101", tmp, video, args.hz, args.duration, args.latency_margin)
            lerobot_row = None
            if args.lerobot_python:
                lerobot_row = run_lerobot(args.lerobot_python, tmp / "so101", tmp, video, args)
        finally:
            emulator.close()
    print(json.dumps({
        "benchmark": "control_loop", "hz": args.hz, "duration_s": args.duration,
        "policy": {"model": "act", "dim_model": args.dim_model, "chunk_size": args.chunk_size,
                   "n_action_steps": args.n_action_steps, "cameras": args.cameras,
                   "image_size": list(args.image_size)},
        "machine": {"cpus": os.cpu_count(), "load_1min": round(os.getloadavg()[0], 2)},
        "emulator_nice": args.emulator_nice,
        "export_s": export_s, "jaxact": jaxact_row, "lerobot": lerobot_row,
    }))
    return 0


if __name__ == "__main__":
    sys.exit(main())
