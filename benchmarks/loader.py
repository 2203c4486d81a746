"""Loader speed: PyAV's raw decode rate vs the loader's first pass, and cached batches/s, in one run.

    python benchmarks/loader.py                      # small synthetic study-layout dataset (about 1-2 min, 2 cores)
    python benchmarks/loader.py --gpu-host           # 24 episodes x 337 frames, native size first, all cores
    python benchmarks/loader.py --study              # 50 episodes x 337 frames, as in the study
    python benchmarks/loader.py --root DATASET_DIR   # an existing LeRobot dataset (``--keep DIR`` keeps a generated one)

The dataset (generated unless ``--root``) has the study's layout: two cameras at 480x640 (AV1, as LeRobot
records), 10 fps, 6-D state and action. Measured, all in this process, with the same files:

- raw (the reference): every mp4 decoded start to end, sequentially, with plain ``container.decode`` and
  ``frame.to_ndarray(format="rgb24")``, PyAV's and FFmpeg's default threading (as LeRobot decodes; libdav1d runs
  about 1.5 threads per core inside each decoder), one Python thread per file (a camera's episodes share one file,
  so at most as many threads as files);
- raw, loader's threading: the same, but each decoder and its swscale with the thread count the loader gives its
  decoders (``max(1, CPUs // decode workers)``, 1 when the workers fill the cores): the "same threads" reference;
- raw, 1 Python thread: the default-threaded decode of the files one after another;
- first pass: ``Loader`` construction until every frame of every camera is in its cache (one sequential decode
  per episode and camera, resized while decoding, parallel over (episode, camera) on the decode workers: the loader
  default), at native size and at ``--image-size``;
- first pass, raw's threads: the same with raw's threading (as many decode workers as raw has Python threads,
  FFmpeg's default threads in each decoder: ``LoaderConfig(decoder_threads=0)``);
- cached: batches/s of batch 8, action horizon 100, both cameras, iterating (with prefetch) from the full cache;
- norm_stats: seconds for ``loader.norm_stats`` (train-only state/action/image stats), after the first pass.

Ratios: first pass / raw, by wall clock (what a user waits for) and per CPU-second (frames per CPU-second of this
process, every thread counted: the work per frame, which holds on a shared, loaded machine where wall-clock
shares depend on how many threads each side runs). Prints progress on stderr and ONE JSON line on stdout.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import tempfile
import threading
import time
from pathlib import Path

import av
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from jaxact.data import open_dataset  # noqa: E402
from jaxact.data.loader import Loader, LoaderConfig, available_cpus  # noqa: E402
from jaxact.features import ACTION, CAMERA_TOP, CAMERA_WRIST, OBS_STATE  # noqa: E402

STUDY_EPISODES = 50
STUDY_FRAMES_PER_EPISODE = 337
STUDY_HW = (480, 640)
FPS = 10


# ------------------------------------------------------------------------------------------ synthetic dataset


def _scene_frames(rng: np.random.Generator, num_frames: int, hw: tuple[int, int], camera: int) -> np.ndarray:
    """(T, H, W, 3) uint8: a textured static background with two moving objects and sensor noise.

    Texture and noise keep the encoded stream (and so the decode cost) closer to a camera's than flat colour.
    The noise cycles through 8 precomputed fields, so generating the --study dataset stays cheap.
    """
    h, w = hw
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    coarse = rng.uniform(0, 1, (h // 16 + 2, w // 16 + 2, 3)).astype(np.float32)
    texture = np.kron(coarse, np.ones((16, 16, 1), np.float32))[:h, :w]
    background = 60 + 80 * texture + 40 * np.sin(xx / (23 + 7 * camera))[..., None] * np.cos(yy / 31)[..., None]
    noisy_backgrounds = [
        np.clip(background + rng.normal(0, 3, (h, w, 1)).astype(np.float32), 0, 255).astype(np.uint8)
        for _ in range(8)
    ]
    frames = np.empty((num_frames, h, w, 3), np.uint8)
    for t in range(num_frames):
        image = frames[t]
        image[...] = noisy_backgrounds[t % 8]
        cx = int((0.2 + 0.6 * (0.5 + 0.5 * np.sin(t / 15.0 + camera))) * w)
        cy = int((0.3 + 0.4 * (0.5 + 0.5 * np.cos(t / 20.0))) * h)
        image[max(cy - 40, 0):cy + 40, max(cx - 30, 0):cx + 30] = (220, 40, 40)  # the cube
        gx = int((0.5 + 0.4 * np.sin(t / 9.0)) * w)
        image[: h // 2, max(gx - 15, 0):gx + 15] = (90, 90, 100)  # the arm
    return frames


def make_dataset(root: Path, num_episodes: int, frames_per_episode: int, hw: tuple[int, int], seed: int = 0):
    """Write a LeRobot v3.0 dataset in the study's layout with jaxact's DatasetWriter."""
    from jaxact.data import DatasetWriter, so101_features

    rng = np.random.default_rng(seed)
    features = so101_features({"top": hw, "wrist": hw})
    with DatasetWriter.create(root, fps=FPS, features=features, robot_type="so101_follower") as writer:
        for episode in range(num_episodes):
            top = _scene_frames(rng, frames_per_episode, hw, camera=0)
            wrist = _scene_frames(rng, frames_per_episode, hw, camera=1)
            state = np.cumsum(rng.normal(0, 1, (frames_per_episode, 6)), axis=0).astype(np.float32)
            action = (state + rng.normal(0, 0.5, state.shape)).astype(np.float32)
            for t in range(frames_per_episode):
                writer.add_frame(
                    {OBS_STATE: state[t], ACTION: action[t], CAMERA_TOP: top[t], CAMERA_WRIST: wrist[t]},
                    task="pick up the red cube and place it in the bin",
                )
            writer.save_episode()


# ------------------------------------------------------------------------------------------ raw PyAV decode


def _decode_file(path: Path, decoder_threads: int | None) -> int:
    container = av.open(str(path))
    try:
        stream = container.streams.video[0]
        options = {}
        if decoder_threads is not None:  # else PyAV's defaults, as LeRobot and jaxact's random access open streams
            stream.thread_count = decoder_threads
            options["threads"] = decoder_threads
        count = 0
        for frame in container.decode(stream):
            frame.to_ndarray(format="rgb24", **options)
            count += 1
        return count
    finally:
        container.close()


def raw_decode(paths: list[Path], num_threads: int, decoder_threads: int | None = None) -> dict:
    """Decode every file once, files spread over num_threads threads; frames/s over the wall time."""
    pending = list(paths)
    lock = threading.Lock()
    counts: list[int] = []
    errors: list[BaseException] = []

    def worker():
        while True:
            with lock:
                if not pending:
                    return
                path = pending.pop(0)
            try:
                counts.append(_decode_file(path, decoder_threads))
            except BaseException as error:  # re-raised below
                errors.append(error)
                return

    threads = [threading.Thread(target=worker) for _ in range(min(num_threads, len(paths)))]
    start, cpu_start = time.perf_counter(), time.process_time()
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    wall_s, cpu_s = time.perf_counter() - start, time.process_time() - cpu_start
    if errors:
        raise errors[0]
    frames = sum(counts)
    return {"frames": frames, "wall_s": wall_s, "fps": frames / wall_s, "cpu_s": cpu_s,
            "frames_per_cpu_s": frames / cpu_s, "threads": len(threads), "decoder_threads": decoder_threads}


# ------------------------------------------------------------------------------------------ loader


def first_pass(ds, config: LoaderConfig) -> tuple[Loader, dict]:
    start, cpu_start = time.perf_counter(), time.process_time()
    loader = Loader(ds, config)
    loader.wait_until_cached()
    wall_s, cpu_s = time.perf_counter() - start, time.process_time() - cpu_start
    frames = loader.num_cached_frames
    return loader, {"frames": frames, "wall_s": wall_s, "fps": frames / wall_s, "cpu_s": cpu_s,
                    "frames_per_cpu_s": frames / cpu_s, "cache_mb": loader.cache_mb,
                    "decoder_threads": loader._decoder_threads}


def cached_batches(loader: Loader, num_batches: int) -> dict:
    iterator = iter(loader)
    next(iterator)  # starts the prefetch threads
    start = time.perf_counter()
    for _ in range(num_batches):
        batch = next(iterator)
    wall_s = time.perf_counter() - start
    iterator.close()
    images = {key: list(value.shape) for key, value in batch.items() if value.ndim == 4}
    return {"batches": num_batches, "wall_s": wall_s, "batches_per_s": num_batches / wall_s, "image_shapes": images}


def parse_size(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected HEIGHTxWIDTH, e.g. 224x224, got {text!r}") from None
    return h, w


def _log(message: str, start: float) -> None:
    print(f"[loader bench {time.perf_counter() - start:7.1f} s] {message}", file=sys.stderr, flush=True)


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--root", type=Path, help="an existing LeRobot dataset (default: generate one)")
    parser.add_argument("--episodes", type=int, default=6)
    parser.add_argument("--frames-per-episode", type=int, default=100)
    parser.add_argument("--study", action="store_true", help="50 episodes x 337 frames, as in the study")
    parser.add_argument("--gpu-host", action="store_true",
                        help="preset for a many-core host: 24 episodes x 337 frames, native size first, one repeat, "
                             "1000 cached batches (about 15 GB of cache at 2x480x640)")
    parser.add_argument("--image-size", type=parse_size, default=(224, 224))
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--action-horizon", type=int, default=100)
    parser.add_argument("--batches", type=int, default=300, help="cached batches timed per image size")
    parser.add_argument("--decode-workers", type=int, default=available_cpus())
    parser.add_argument("--batch-workers", type=int, default=LoaderConfig.num_batch_workers)
    parser.add_argument("--prefetch", type=int, default=LoaderConfig.prefetch)
    parser.add_argument("--cache-dir", help="memory-mapped cache files here instead of RAM")
    parser.add_argument("--repeats", type=int, default=3, help="interleaved repeats of the decode passes (best)")
    parser.add_argument("--no-stats", action="store_true", help="skip timing loader.norm_stats")
    parser.add_argument("--skip-native", action="store_true", help="skip the native-size loader passes")
    parser.add_argument("--skip-resized", action="store_true", help="skip the --image-size loader passes")
    parser.add_argument("--keep", type=Path, help="keep the generated dataset in this folder")
    args = parser.parse_args(argv)
    if args.study:
        args.episodes, args.frames_per_episode = STUDY_EPISODES, STUDY_FRAMES_PER_EPISODE
    if args.gpu_host:
        args.episodes, args.frames_per_episode = 24, STUDY_FRAMES_PER_EPISODE
        args.repeats, args.batches = 1, 1000
    clock = time.perf_counter()

    scratch = None
    generate_s = None
    if args.root is None:
        root = args.keep if args.keep is not None else Path(tempfile.mkdtemp(prefix="jaxact-loader-bench-")) / "ds"
        scratch = None if args.keep is not None else root.parent
        _log(f"writing {args.episodes} episodes x {args.frames_per_episode} frames x 2 cameras 480x640 to {root}", clock)
        start = time.perf_counter()
        make_dataset(root, args.episodes, args.frames_per_episode, STUDY_HW)
        generate_s = time.perf_counter() - start
    else:
        root = args.root
    try:
        ds = open_dataset(root)
        videos = sorted((Path(root) / "videos").rglob("*.mp4"))
        if not videos:
            raise SystemExit(f"{root}: no mp4 files under videos/ (the benchmark measures video decoding)")

        def best(runs: list[dict]) -> dict:
            top = max(runs, key=lambda run: run["fps"])
            return {**top, **{f"all_{key}": [round(run[key], 2) for run in runs]
                              for key in ("fps", "frames_per_cpu_s")}}

        def config(image_size, raw_threads=False):
            return LoaderConfig(
                batch_size=args.batch_size, action_horizon=args.action_horizon, image_size=image_size,
                seed=0, repeat=True, prefetch=args.prefetch, num_batch_workers=args.batch_workers,
                num_decode_workers=min(args.decode_workers, len(videos)) if raw_threads else args.decode_workers,
                decoder_threads=0 if raw_threads else None, cache_budget_mb=1e9, cache_dir=args.cache_dir,
            )

        # The loader's per-decoder threads (jaxact.data.loader: max(1, CPUs // decode workers)).
        num_jobs = ds.num_episodes * len(ds.camera_keys)
        loader_decoder_threads = max(1, available_cpus() // min(args.decode_workers, num_jobs))
        sizes = ([] if args.skip_native else [("native", None)]) + ([] if args.skip_resized else [("resized", args.image_size)])
        raw_runs, raw_same_runs, raw_1_runs = [], [], []
        first_runs = {name: [] for name, _ in sizes}
        raw_thread_runs = {name: [] for name, _ in sizes}
        cached, stats_s = {}, {}
        # Interleaved repeats (best of each): on a shared machine the load changes between measurements.
        for repeat in range(args.repeats):
            _log(f"repeat {repeat + 1}/{args.repeats}: raw decode of {len(videos)} files", clock)
            raw_runs.append(raw_decode(videos, args.decode_workers))
            raw_same_runs.append(raw_decode(videos, args.decode_workers, loader_decoder_threads))
            if repeat == 0:
                raw_1_runs.append(raw_decode(videos, 1))
            for name, size in sizes:
                _log(f"repeat {repeat + 1}/{args.repeats}: loader first pass with raw's threads, {name}", clock)
                loader, first = first_pass(ds, config(size, raw_threads=True))
                loader.close()
                raw_thread_runs[name].append(first)
                _log(f"repeat {repeat + 1}/{args.repeats}: loader first pass, {name}", clock)
                loader, first = first_pass(ds, config(size))
                with loader:
                    first_runs[name].append(first)
                    if repeat == args.repeats - 1:
                        _log(f"cached batches, {name}", clock)
                        cached[name] = cached_batches(loader, args.batches)
                        if not args.no_stats:
                            start = time.perf_counter()
                            loader.norm_stats
                            stats_s[name] = time.perf_counter() - start
        raw, raw_same, raw_1 = best(raw_runs), best(raw_same_runs), best(raw_1_runs)
        results = {
            name: {"image_size": list(size) if size else None, "first_pass": best(first_runs[name]),
                   "first_pass_raw_threads": best(raw_thread_runs[name]),
                   "cached": cached[name], **({"norm_stats_s": stats_s[name]} if name in stats_s else {})}
            for name, size in sizes
        }

        def per_cpu_ratio(name, reference_runs, runs=first_runs):
            return float(np.median([f["frames_per_cpu_s"] / r["frames_per_cpu_s"]
                                    for f, r in zip(runs[name], reference_runs)]))

        report = {
            "benchmark": "loader",
            "dataset": {
                "root": str(root), "generated": args.root is None, "generate_s": generate_s,
                "episodes": int(ds.num_episodes), "frames": int(ds.num_frames), "cameras": list(ds.camera_keys),
                "fps": ds.fps, "video_files": len(videos),
                "video_mb": round(sum(p.stat().st_size for p in videos) / 2**20, 2),
                "codec": probe_codec(videos[0]),
            },
            "host": {"cpu_count": os.cpu_count(), "cpus_available": available_cpus(),
                     "python": platform.python_version(), "pyav": av.__version__, "numpy": np.__version__,
                     "load_average_1m": os.getloadavg()[0] if hasattr(os, "getloadavg") else None},
            # raw: one Python thread per file (at most the number of files), FFmpeg's default threads under each;
            # raw_same_threads: decoders as the loader runs them. The loader runs decode_workers Python threads,
            # one (episode, camera) at a time each, with loader_decoder_threads FFmpeg threads per decoder.
            "threads": {"decode_workers": args.decode_workers, "loader_decoder_threads": loader_decoder_threads,
                        "batch_workers": args.batch_workers, "prefetch": args.prefetch,
                        "raw_decode_threads": raw["threads"], "raw_decoder_threads": "FFmpeg default"},
            "batch_size": args.batch_size, "action_horizon": args.action_horizon,
            "raw_decode": raw, "raw_decode_same_threads": raw_same, "raw_decode_1_thread": raw_1,
            **results,
            # Wall-clock ratios use the best run of each; per-CPU-second ratios are medians over the interleaved
            # repeats (they compare the work per frame and hold under load).
            "ratios": {
                **{f"{name}_first_pass_over_raw_wall": results[name]["first_pass"]["fps"] / raw["fps"]
                   for name in results},
                **{f"{name}_first_pass_over_raw_per_cpu_s": per_cpu_ratio(name, raw_runs) for name in results},
                **{f"{name}_first_pass_over_raw_same_threads_wall":
                   results[name]["first_pass"]["fps"] / raw_same["fps"] for name in results},
                **{f"{name}_first_pass_over_raw_same_threads_per_cpu_s": per_cpu_ratio(name, raw_same_runs)
                   for name in results},
                **{f"{name}_first_pass_raw_threads_over_raw_wall":
                   results[name]["first_pass_raw_threads"]["fps"] / raw["fps"] for name in results},
                **{f"{name}_first_pass_raw_threads_over_raw_per_cpu_s":
                   per_cpu_ratio(name, raw_runs, raw_thread_runs) for name in results},
            },
            "goals": {
                "first_pass_over_raw_min": 0.8,
                "cached_batches_per_s_min": {"224x224_on_2_cores": 200, "480x640_on_16_cores": 150},
            },
            "total_s": time.perf_counter() - clock,
        }
        for name in results:
            first, cached_run = results[name]["first_pass"], results[name]["cached"]
            print(
                f"{name:8s} raw {raw['fps']:7.1f} fps ({raw['frames_per_cpu_s']:6.1f}/cpu-s) | same threads "
                f"{raw_same['fps']:7.1f} fps ({raw_same['frames_per_cpu_s']:6.1f}/cpu-s) | first pass "
                f"{first['fps']:7.1f} fps ({first['frames_per_cpu_s']:6.1f}/cpu-s), raw's threads "
                f"{results[name]['first_pass_raw_threads']['fps']:7.1f} fps | cached "
                f"{cached_run['batches_per_s']:7.1f} batches/s of {args.batch_size} at "
                f"{cached_run['image_shapes'][ds.camera_keys[0]][1:3]}",
                file=sys.stderr,
            )
        print(json.dumps(report))
        return report
    finally:
        if scratch is not None:
            shutil.rmtree(scratch, ignore_errors=True)


def probe_codec(path: Path) -> str:
    with av.open(str(path)) as container:
        return container.streams.video[0].codec_context.name


if __name__ == "__main__":
    main()
