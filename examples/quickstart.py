"""jaxact end to end on a CPU with built-in defaults.

Writes a small LeRobotDataset v3.0 in the study's layout (two cameras, 6-D state and action, 10 fps) with
``jaxact.data.DatasetWriter``, reads it back with ``open_dataset``, splits it by episode, and streams
training batches of action chunks through ``jaxact.data.Loader``, printing what it measured.

    python examples/quickstart.py [--out runs/quickstart] [--episodes 6] [--frames 40]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

import jaxact.data as jd
from jaxact.features import ACTION, OBS_STATE

TASK = "Pick up the cube and place it in the bowl."


def synthetic_episode(rng: np.random.Generator, num_frames: int, camera_shapes: dict[str, tuple[int, int]]):
    """Yields frames of a smooth joint trajectory and images of a moving square (uint8 (H, W, 3))."""
    start_deg, goal_deg = rng.uniform(-40, 40, size=(2, 6)).astype(np.float32)
    for t in range(num_frames):
        alpha = t / max(num_frames - 1, 1)
        state = (1 - alpha) * start_deg + alpha * goal_deg
        frame = {OBS_STATE: state, ACTION: state + (goal_deg - start_deg) / max(num_frames - 1, 1)}
        for camera, (height, width) in camera_shapes.items():
            image = np.full((height, width, 3), 40, np.uint8)
            image[..., 2] = np.linspace(30, 200, width, dtype=np.uint8)[None, :]
            row, col = int(alpha * (height - 16)), int((1 - alpha) * (width - 16))
            image[row : row + 16, col : col + 16] = (230, 180, 40)
            frame[f"observation.images.{camera}"] = image
        yield frame


def write_dataset(root: Path, num_episodes: int, num_frames: int, camera_shapes, seed: int) -> None:
    rng = np.random.default_rng(seed)
    features = jd.so101_features(camera_shapes)
    with jd.DatasetWriter.create(root, fps=10, features=features, robot_type="so101_follower", overwrite=True) as writer:
        for _ in range(num_episodes):
            for frame in synthetic_episode(rng, num_frames, camera_shapes):
                writer.add_frame(frame, task=TASK)
            writer.save_episode()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("runs/quickstart"))
    parser.add_argument("--episodes", type=int, default=6)
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    root = args.out / "dataset"
    camera_shapes = {"top": (96, 128), "wrist": (96, 128)}
    t0 = time.perf_counter()
    write_dataset(root, args.episodes, args.frames, camera_shapes, args.seed)
    write_s = time.perf_counter() - t0

    ds = jd.open_dataset(root)
    split = jd.split_episodes(ds.episode_indices, (0.67, 0.17, 0.16), seed=args.seed)
    config = jd.LoaderConfig(batch_size=8, action_horizon=100, image_size=(96, 128), seed=args.seed, repeat=True)
    num_batches = 50
    with jd.Loader(ds, config, episodes=split["train"]) as loader:
        t0 = time.perf_counter()
        batch = next(iter(loader))
        first_batch_s = time.perf_counter() - t0
        iterator = iter(loader)
        t0 = time.perf_counter()
        for _ in range(num_batches):
            batch = next(iterator)
        batches_per_s = num_batches / (time.perf_counter() - t0)
        norm_stats = loader.norm_stats
    jd.save_norm_stats(args.out / "norm_stats.json", norm_stats)

    report = {
        "dataset": str(root),
        "episodes": ds.num_episodes,
        "frames": ds.num_frames,
        "cameras": list(ds.camera_keys),
        "split": {name: value.tolist() for name, value in split.items()},
        "write_s": round(write_s, 2),
        "first_batch_s": round(first_batch_s, 3),
        "cached_batches_per_s": round(batches_per_s, 1),
        "batch_shapes": {key: "x".join(map(str, np.shape(value))) for key, value in batch.items()},
        "padded_action_fraction": float(np.mean(batch["action_is_pad"])),
    }
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
