"""The streaming training loader: episode split, train-only stats, decode-once frame cache, action chunks.

```python
split = split_episodes(ds.episode_indices, (40, 5, 5), seed=0)
config = LoaderConfig(batch_size=8, action_horizon=100, image_size=(224, 224), seed=0)
with Loader(ds, config, episodes=split["train"]) as loader:
    stats = loader.norm_stats            # state/action/images of the loader's episodes only
    for batch in loader:                 # one epoch (``repeat=True``: never ends)
        ...                              # batch: dict of numpy arrays, raw units, uint8 images
    position = loader.state_dict()       # plain ints: save beside the checkpoint, ``load_state_dict`` resumes
```

How it works:

- Every frame of the loader's episodes is one sample. The sample order of epoch ``e`` is a permutation drawn from
  ``(seed, e)`` alone, so a run that resumes at ``(epoch, position)`` yields exactly the batches the uninterrupted
  run would have yielded.
- Frames are decoded **once**: at construction, ``num_decode_workers`` threads decode each (episode, camera)
  sequentially with ``ds.decode_episode_frames`` (resized while decoding, each frame converted straight into its
  cache row; datasets without it: ``ds.iter_episode_frames``) into one uint8 array per camera,
  ``(num_samples, H, W, 3)``, in RAM (an anonymous memory mapping) or, with ``cache_dir``, in a memory-mapped file
  per camera. Before decoding an episode its worker faults the episode's cache pages in with one
  ``madvise(MADV_POPULATE_WRITE)`` (Linux >= 5.14; elsewhere pages fault on first write): a page fault per 4 KiB
  during the copy cost about 0.5 ms per 480x640 frame, a quarter of its decode; in bulk, the kernel's zeroing
  costs about 0.15 ms. Each decoder gets
  ``max(1, CPUs // decode threads)`` FFmpeg threads, so the workers never oversubscribe the cores (libdav1d
  otherwise starts about 1.5 threads per core in every decoder). Batches of the first epoch wait only for the
  episodes they need; every later batch is a fancy-indexing gather from the cache.
- The cache must hold every frame: when it does not fit in ``cache_budget_mb`` (RAM) or on the disk under
  ``cache_dir``, the constructor raises ``CacheBudgetError`` naming the megabytes needed, before decoding anything.
  There is no eviction: random sampling over all frames would re-decode whole episodes for nearly every batch.
- ``prefetch`` batches are assembled ahead by ``num_batch_workers`` background threads; an error raised in any
  worker is re-raised in the consumer, the same exception object with its original message.
"""

from __future__ import annotations

import atexit
import collections
import ctypes
import dataclasses
import mmap
import os
import sys
import queue
import shutil
import tempfile
import threading
import weakref
from concurrent.futures import CancelledError, Future
from typing import Any, Callable, Iterator, Mapping, Sequence

import numpy as np

from jaxact.data.errors import DatasetError
from jaxact.data.stats import aggregate_stats, compute_episode_stats, image_moments
from jaxact.features import ACTION, ACTION_IS_PAD, OBS_STATE

__all__ = [
    "CacheBudgetError",
    "Loader",
    "LoaderConfig",
    "epoch_permutation",
    "gather_action_chunks",
    "prefault",
    "split_episodes",
]

_MB = 1 << 20
_POLL_S = 0.05  # how often waiting threads look at the stop flag


_MADV_POPULATE_WRITE = 23  # <linux/mman.h>, Linux >= 5.14 (not exported by Python 3.11's mmap module)
_madvise = None
if sys.platform.startswith("linux"):
    try:
        _madvise = ctypes.CDLL(None, use_errno=True).madvise  # a CDLL call releases the GIL
        _madvise.argtypes = (ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int)
        _madvise.restype = ctypes.c_int
    except (OSError, AttributeError):
        _madvise = None


def prefault(array: np.ndarray) -> bool:
    """Fault in the pages under a C-contiguous array, writable, in one system call; True when it did.

    ``madvise(MADV_POPULATE_WRITE)`` maps every page without touching its bytes (the contents are unchanged), at a
    fraction of the cost of one fault per page during the first write. False (nothing done) where the platform or
    kernel lacks it; the pages then fault on first write as usual.
    """
    global _madvise
    if _madvise is None or array.size == 0 or not array.flags.c_contiguous:
        return False
    start = array.ctypes.data
    aligned = start - start % mmap.PAGESIZE
    if _madvise(aligned, start + array.nbytes - aligned, _MADV_POPULATE_WRITE) != 0:
        if ctypes.get_errno() == 22:  # EINVAL: a kernel older than 5.14; stop trying
            _madvise = None
        return False
    return True


def _anonymous_array(shape: tuple[int, ...]) -> np.ndarray:
    """A zeroed uint8 array of ``shape`` in its own private, page-aligned anonymous mapping (pages fault in on use).

    Private, not Python's default shared mapping (shmem, slower to fault), and on 4 KiB pages: decoding into it
    measured 549 frames/CPU-s at 480x640, against 520 shared and 484 with transparent huge pages advised.
    """
    nbytes = int(np.prod(shape))
    if not hasattr(mmap, "MAP_PRIVATE"):  # Windows: no such flags; numpy's allocator instead
        return np.zeros(shape, dtype=np.uint8)
    mapping = mmap.mmap(-1, max(nbytes, 1), flags=mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS)
    return np.frombuffer(mapping, dtype=np.uint8, count=nbytes).reshape(shape)


class CacheBudgetError(ValueError):
    """The decoded-frame cache does not fit in the configured RAM budget or on the cache disk."""


@dataclasses.dataclass(frozen=True)
class LoaderConfig:
    """Loader settings (saved as JSON beside checkpoints with ``to_dict``).

    batch_size: samples per batch. action_horizon: K, the length of each action chunk.
    image_size: (height, width) of the images in batches and in the cache; None keeps each camera's native size.
    seed: seeds the per-epoch sample permutation. shuffle: False keeps the episodes' frame order.
    drop_last: drop the last, smaller batch of each epoch (keeps one batch shape for a jitted step).
    repeat: True makes iteration endless, crossing epoch boundaries (step-based training).
    prefetch: batches assembled ahead of the consumer. num_batch_workers: threads assembling them.
    num_decode_workers: threads decoding (episode, camera) pairs into the cache (None: the CPUs available).
    decoder_threads: FFmpeg threads inside each decoder (and its swscale); None: ``max(1, CPUs // decode
        workers)``, so the workers fill the cores without oversubscribing them; 0: FFmpeg's default (libdav1d
        about 1.5 threads per core in every decoder), as PyAV and LeRobot decode.
    cache_budget_mb: the most RAM the frame cache may take (ignored when cache_dir is set).
    cache_dir: None keeps the cache in RAM; a folder holds one memory-mapped uint8 file per camera instead
        (removed at ``close``).
    """

    batch_size: int = 8
    action_horizon: int = 100
    image_size: tuple[int, int] | None = None
    seed: int = 0
    shuffle: bool = True
    drop_last: bool = True
    repeat: bool = False
    prefetch: int = 4
    num_batch_workers: int = 2
    num_decode_workers: int | None = None
    decoder_threads: int | None = None
    cache_budget_mb: float = 8192.0
    cache_dir: str | None = None

    def __post_init__(self):
        def positive_int(name, value):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"LoaderConfig.{name} must be a positive int, got {value!r}")

        positive_int("batch_size", self.batch_size)
        positive_int("action_horizon", self.action_horizon)
        positive_int("prefetch", self.prefetch)
        positive_int("num_batch_workers", self.num_batch_workers)
        if self.num_decode_workers is not None:
            positive_int("num_decode_workers", self.num_decode_workers)
        if self.decoder_threads is not None and (
            isinstance(self.decoder_threads, bool) or not isinstance(self.decoder_threads, (int, np.integer))
            or self.decoder_threads < 0
        ):
            raise ValueError(
                f"LoaderConfig.decoder_threads must be None (auto), 0 (FFmpeg's default) or a positive int, "
                f"got {self.decoder_threads!r}"
            )
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise ValueError(f"LoaderConfig.seed must be a non-negative int, got {self.seed!r}")
        if self.image_size is not None:
            size = tuple(self.image_size)
            if len(size) != 2 or not all(
                isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v > 0 for v in size
            ):
                raise ValueError(
                    f"LoaderConfig.image_size must be None or (height, width) positive ints, got {self.image_size!r}"
                )
            object.__setattr__(self, "image_size", (int(size[0]), int(size[1])))
        if not isinstance(self.cache_budget_mb, (int, float)) or not self.cache_budget_mb >= 0:
            raise ValueError(f"LoaderConfig.cache_budget_mb must be a number >= 0, got {self.cache_budget_mb!r}")
        if self.cache_dir is not None:
            object.__setattr__(self, "cache_dir", os.fspath(self.cache_dir))

    def to_dict(self) -> dict:
        """JSON-ready dict; ``LoaderConfig(**d)`` rebuilds the config."""
        d = dataclasses.asdict(self)
        if d["image_size"] is not None:
            d["image_size"] = list(d["image_size"])
        return d


# ---------------------------------------------------------------------------------------------------------------
# Pure pieces: split, order, chunks.


def split_episodes(
    episode_indices: Sequence[int] | np.ndarray,
    split: Sequence[float] = (40, 5, 5),
    seed: int = 0,
) -> dict[str, np.ndarray]:
    """Seeded split of whole episodes (never of frames) into {"train", "val", "test"} sorted int64 arrays.

    split: three counts that sum to the number of episodes, e.g. (40, 5, 5) of 50, or three fractions that sum
    to 1, e.g. (0.8, 0.1, 0.1); val and test get ``round(fraction * E)`` episodes and train the rest. A non-zero
    val or test fraction that rounds to no episode is a ValueError (an empty validation split would be silent).
    The same (episodes, split, seed) always gives the same split.
    """
    episodes = np.asarray(episode_indices)
    if episodes.ndim != 1 or not (episodes.size == 0 or np.issubdtype(episodes.dtype, np.integer)):
        raise ValueError(f"split_episodes: episode_indices must be a 1-D array of ints, got {episodes!r}")
    episodes = episodes.astype(np.int64)
    if np.unique(episodes).size != episodes.size:
        raise ValueError(f"split_episodes: episode_indices has repeated values: {episodes.tolist()}")
    num_episodes = episodes.size
    parts = list(split)
    if len(parts) != 3:
        raise ValueError(f"split_episodes: split must have 3 entries (train, val, test), got {split!r}")
    if any(isinstance(p, bool) or not isinstance(p, (int, float, np.integer, np.floating)) or p < 0 for p in parts):
        raise ValueError(f"split_episodes: split entries must be non-negative numbers, got {split!r}")
    if all(isinstance(p, (int, np.integer)) for p in parts):
        counts = [int(p) for p in parts]
        if sum(counts) != num_episodes:
            raise ValueError(
                f"split_episodes: split counts {tuple(counts)} sum to {sum(counts)}, expected the number of "
                f"episodes, {num_episodes} (or give fractions that sum to 1)"
            )
    else:
        if abs(sum(float(p) for p in parts) - 1.0) > 1e-6:
            raise ValueError(f"split_episodes: split fractions {tuple(parts)} must sum to 1")
        num_val = int(round(float(parts[1]) * num_episodes))
        num_test = int(round(float(parts[2]) * num_episodes))
        for name, fraction, count, example in (("val", parts[1], num_val, (1, 0)),
                                               ("test", parts[2], num_test, (0, 1))):
            if fraction > 0 and count == 0:
                raise ValueError(
                    f"split_episodes: {name} fraction {fraction:g} of {num_episodes} episodes rounds to 0 episodes; "
                    f"give episode counts instead, e.g. {(max(num_episodes - 1, 0), *example)}, or a {name} fraction "
                    f"of at least {0.5 / max(num_episodes, 1):.3g}"
                )
        counts = [num_episodes - num_val - num_test, num_val, num_test]
        if counts[0] < 0:
            raise ValueError(f"split_episodes: split {tuple(parts)} leaves no training episodes of {num_episodes}")
    order = np.random.default_rng(np.random.SeedSequence([int(seed), 0x5EED])).permutation(np.sort(episodes))
    bounds = np.cumsum([0] + counts)
    return {
        name: np.sort(order[bounds[i]:bounds[i + 1]]) for i, name in enumerate(("train", "val", "test"))
    }


def epoch_permutation(num_samples: int, seed: int, epoch: int, shuffle: bool = True) -> np.ndarray:
    """(num_samples,) int64 sample order of one epoch, a function of (seed, epoch) only."""
    if not shuffle:
        return np.arange(num_samples, dtype=np.int64)
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), int(epoch)]))
    return rng.permutation(num_samples).astype(np.int64)


def gather_action_chunks(
    actions: np.ndarray, episode_end: np.ndarray, sample_indices: np.ndarray, horizon: int
) -> tuple[np.ndarray, np.ndarray]:
    """Action chunks of the given samples, LeRobot's padding (steps past the episode end repeat its last action).

    actions: (N, A) every sample's action; episode_end: (N,) one past the last sample of each sample's episode;
    sample_indices: (B,) int. Returns ``chunk`` (B, horizon, A) and ``is_pad`` (B, horizon) bool.
    """
    sample_indices = np.asarray(sample_indices, dtype=np.int64)
    steps = sample_indices[:, None] + np.arange(horizon, dtype=np.int64)[None, :]
    last = episode_end[sample_indices][:, None] - 1
    is_pad = steps > last
    return actions[np.minimum(steps, last)], is_pad


def _camera_hw(features: Mapping[str, Any], camera_key: str) -> tuple[int, int]:
    """Native (height, width) of a camera from info.json's feature entry."""
    feature = features.get(camera_key)
    if feature is None or "shape" not in feature:
        raise DatasetError(f"features[{camera_key!r}]: expected an entry with a 'shape', got {feature!r}")
    shape = [int(v) for v in feature["shape"]]
    names = list(feature.get("names") or [])
    if len(shape) != 3:
        raise DatasetError(f"features[{camera_key!r}]['shape']: expected 3 dims (H, W, C), got {shape}")
    if names[:1] in (["channels"], ["channel"]) or (not names and shape[0] == 3 and shape[2] != 3):
        return shape[1], shape[2]
    return shape[0], shape[1]


# ---------------------------------------------------------------------------------------------------------------
# Threads.


def available_cpus() -> int:
    """CPUs this process may run on (its affinity mask where the OS has one, else os.cpu_count())."""
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return os.cpu_count() or 1


class _WorkerPool:
    """Daemon threads running submitted callables into Futures; never blocks interpreter exit."""

    def __init__(self, num_threads: int, name: str):
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._threads = [
            threading.Thread(target=self._run, name=f"{name}-{i}", daemon=True) for i in range(num_threads)
        ]
        for thread in self._threads:
            thread.start()

    def submit(self, fn: Callable, *args) -> Future:
        future: Future = Future()
        self._queue.put((future, fn, args))
        return future

    def _run(self):
        while True:
            item = self._queue.get()
            if item is None:
                return
            future, fn, args = item
            if not future.set_running_or_notify_cancel():
                continue
            try:
                result = fn(*args)
            except BaseException as error:  # handed to the consumer, which re-raises it
                future.set_exception(error)
            else:
                future.set_result(result)

    def shutdown(self, timeout_s: float) -> None:
        """Cancel queued work, stop the threads and wait up to timeout_s for running work to notice."""
        while True:
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                break
            if item is not None:
                item[0].cancel()
        for _ in self._threads:
            self._queue.put(None)
        for thread in self._threads:
            if thread is not threading.current_thread():
                thread.join(timeout_s)


_OPEN_LOADERS: "weakref.WeakSet[Loader]" = weakref.WeakSet()


@atexit.register
def _close_open_loaders():
    for loader in list(_OPEN_LOADERS):
        loader.close()


class _Stopped(Exception):
    """Raised inside workers when the loader is closed."""


# ---------------------------------------------------------------------------------------------------------------
# The loader.


class Loader:
    """Batches of whole-episode samples with action chunks, from a decode-once frame cache.

    ds: a ``jaxact.data`` dataset (uses episode_indices, episode_lengths, camera_keys, features,
    episode_columns, iter_episode_frames). episodes: the episode_index values to draw from (default: all).

    Batches: ``observation.state`` (B, A) float32, ``action`` (B, K, A) float32, ``action_is_pad`` (B, K) bool,
    ``observation.images.<cam>`` (B, H, W, 3) uint8, ``episode_index`` (B,) int64, ``frame_index`` (B,) int64.
    """

    def __init__(self, ds, config: LoaderConfig | None = None, episodes: Sequence[int] | np.ndarray | None = None):
        self.config = config if config is not None else LoaderConfig()
        if not isinstance(self.config, LoaderConfig):
            raise TypeError(f"Loader: config must be a LoaderConfig, got {type(self.config).__name__}")
        self._ds = ds
        self._closed = False
        self._stop = threading.Event()
        self._decode_pool: _WorkerPool | None = None
        self._batch_pool: _WorkerPool | None = None
        self._cache_files: list[str] = []
        self._iterating = False
        self._epoch = 0
        self._position = 0
        self._norm_stats: dict | None = None

        self._decode_cond = threading.Condition()
        self._num_cached_frames = 0
        self.episodes = np.zeros(0, np.int64)
        self.num_samples, self.camera_keys, self._image_hw, self.cache_mb = 0, (), {}, 0.0
        try:
            self._load_columns(episodes)
            if self.steps_per_epoch == 0:
                raise ValueError(
                    f"Loader: batch_size={self.config.batch_size} with drop_last=True leaves no batch in an epoch of "
                    f"{self.num_samples} samples ({len(self.episodes)} episodes); lower batch_size or set drop_last=False"
                )
            self._image_hw = {key: self.config.image_size or _camera_hw(ds.features, key) for key in self.camera_keys}
            self._allocate_cache()
            self._start_decoding()
        except BaseException:
            self.close()  # threads and cache files made so far
            raise
        _OPEN_LOADERS.add(self)

    # -- construction -------------------------------------------------------------------------------------------

    def _load_columns(self, episodes):
        ds = self._ds
        all_episodes = np.asarray(ds.episode_indices, dtype=np.int64)
        all_lengths = np.asarray(ds.episode_lengths, dtype=np.int64)
        if episodes is None:
            episodes = all_episodes
        episodes = np.asarray(episodes)
        if episodes.ndim != 1 or episodes.size == 0 or not np.issubdtype(episodes.dtype, np.integer):
            raise ValueError(f"Loader: episodes must be a non-empty 1-D array of episode_index ints, got {episodes!r}")
        episodes = episodes.astype(np.int64)
        if np.unique(episodes).size != episodes.size:
            raise ValueError(f"Loader: episodes has repeated values: {episodes.tolist()}")
        unknown = np.setdiff1d(episodes, all_episodes)
        if unknown.size:
            raise DatasetError(
                f"{ds.root}: episodes {unknown.tolist()} are not in the dataset (episode_index values: "
                f"{all_episodes.tolist()})"
            )
        self.episodes = np.sort(episodes)
        self.episode_lengths = all_lengths[np.searchsorted(all_episodes, self.episodes)]
        self.episode_starts = np.concatenate([[0], np.cumsum(self.episode_lengths)[:-1]]).astype(np.int64)
        self.num_samples = int(self.episode_lengths.sum())
        self.camera_keys = tuple(ds.camera_keys)

        states, actions, frame_indices = [], [], []
        for episode_index, length in zip(self.episodes.tolist(), self.episode_lengths.tolist()):
            columns = ds.episode_columns(episode_index)
            for key in (OBS_STATE, ACTION):
                if key not in columns:
                    raise DatasetError(
                        f"{ds.root}: episode {episode_index} has no {key!r} column (columns: {sorted(columns)})"
                    )
                if len(columns[key]) != length:
                    raise DatasetError(
                        f"{ds.root}: episode {episode_index} column {key!r} has {len(columns[key])} rows, "
                        f"expected the episode length {length}"
                    )
            states.append(np.asarray(columns[OBS_STATE], dtype=np.float32).reshape(length, -1))
            actions.append(np.asarray(columns[ACTION], dtype=np.float32).reshape(length, -1))
            frame_index = columns.get("frame_index")
            frame_indices.append(
                np.arange(length, dtype=np.int64) if frame_index is None else np.asarray(frame_index, np.int64).reshape(length)
            )
        self._state = np.concatenate(states)
        self._action = np.concatenate(actions)
        self._frame_index = np.concatenate(frame_indices)
        self._sample_episode = np.repeat(np.arange(self.episodes.size), self.episode_lengths)  # position in episodes
        self._episode_index = self.episodes[self._sample_episode]
        self._episode_end = (self.episode_starts + self.episode_lengths)[self._sample_episode]

    def _allocate_cache(self):
        config = self.config
        frame_bytes = {key: h * w * 3 for key, (h, w) in self._image_hw.items()}
        needed_mb = self.num_samples * sum(frame_bytes.values()) / _MB
        self.cache_mb = needed_mb
        what = (
            f"{self.num_samples} frames x {len(self.camera_keys)} cameras at "
            + ", ".join(f"{h}x{w}" for h, w in self._image_hw.values())
        )
        self._cache: dict[str, np.ndarray] = {}
        if not self.camera_keys:
            return
        if config.cache_dir is None:
            if needed_mb > config.cache_budget_mb:
                raise CacheBudgetError(
                    f"Loader: the frame cache needs {needed_mb:.1f} MB ({what}, uint8), above "
                    f"cache_budget_mb={config.cache_budget_mb}; raise cache_budget_mb, lower image_size, or set "
                    f"cache_dir to keep the frames in a memory-mapped file on disk"
                )
            for key in self.camera_keys:
                h, w = self._image_hw[key]
                self._cache[key] = _anonymous_array((self.num_samples, h, w, 3))
            return
        if os.path.exists(config.cache_dir) and not os.path.isdir(config.cache_dir):
            raise ValueError(f"LoaderConfig.cache_dir={config.cache_dir!r} exists and is not a folder")
        os.makedirs(config.cache_dir, exist_ok=True)
        free_mb = shutil.disk_usage(config.cache_dir).free / _MB
        if needed_mb > free_mb:
            raise CacheBudgetError(
                f"Loader: the frame cache needs {needed_mb:.1f} MB ({what}, uint8) but {config.cache_dir} has "
                f"{free_mb:.1f} MB free; free space there, choose another cache_dir, or lower image_size"
            )
        for key in self.camera_keys:
            h, w = self._image_hw[key]
            handle, path = tempfile.mkstemp(prefix=f"jaxact-cache-{key}-{h}x{w}-", suffix=".u8", dir=config.cache_dir)
            os.close(handle)
            self._cache_files.append(path)
            self._cache[key] = np.asarray(
                np.memmap(path, dtype=np.uint8, mode="w+", shape=(self.num_samples, h, w, 3))
            )

    def _start_decoding(self):
        num_episodes = self.episodes.size
        self._cameras_done = np.zeros(num_episodes, dtype=np.int64)
        self._decode_error: BaseException | None = None
        self._decode_futures: list[Future] = []
        self._decoder_threads: int | None = None
        if not self.camera_keys:
            return
        num_workers = min(self.config.num_decode_workers or available_cpus(), num_episodes * len(self.camera_keys))
        threads = self.config.decoder_threads
        # None for the reader means FFmpeg's default threading.
        self._decoder_threads = (max(1, available_cpus() // num_workers) if threads is None
                                 else None if threads == 0 else int(threads))
        self._decode_pool = _WorkerPool(num_workers, "jaxact-decode")
        for position in range(num_episodes):
            for key in self.camera_keys:
                self._decode_futures.append(self._decode_pool.submit(self._decode_episode, position, key))

    # -- decoding -----------------------------------------------------------------------------------------------

    def _decode_episode(self, position: int, camera_key: str) -> None:
        """Decodes one episode of one camera sequentially into its rows of the cache."""
        try:
            episode_index = int(self.episodes[position])
            length = int(self.episode_lengths[position])
            start = int(self.episode_starts[position])
            rows = self._cache[camera_key][start:start + length]
            prefault(rows)
            if hasattr(self._ds, "decode_episode_frames"):
                count = self._ds.decode_episode_frames(
                    episode_index, camera_key, rows, size=self.config.image_size, threads=self._decoder_threads,
                    stop=self._stop.is_set,
                )
                if self._stop.is_set():
                    raise _Stopped()
            else:
                count = self._copy_frames(episode_index, camera_key, rows)
            if count != length:
                raise DatasetError(
                    f"{self._ds.root}: episode {episode_index} camera {camera_key!r} decoded {count} frames, "
                    f"expected its {length}"
                )
        except _Stopped:
            return
        except BaseException as error:
            with self._decode_cond:
                if self._decode_error is None:
                    self._decode_error = error
                self._decode_cond.notify_all()
            raise
        with self._decode_cond:
            self._cameras_done[position] += 1
            self._num_cached_frames += length
            self._decode_cond.notify_all()

    def _copy_frames(self, episode_index: int, camera_key: str, rows: np.ndarray) -> int:
        """Copies ``ds.iter_episode_frames`` into ``rows`` (datasets without ``decode_episode_frames``)."""
        length = len(rows)
        h, w = self._image_hw[camera_key]
        count = 0
        frames = self._ds.iter_episode_frames(episode_index, camera_key, size=self.config.image_size)
        try:
            for frame in frames:
                if self._stop.is_set():
                    raise _Stopped()
                if count >= length:
                    raise DatasetError(
                        f"{self._ds.root}: episode {episode_index} camera {camera_key!r} decoded more than "
                        f"its {length} frames"
                    )
                if frame.shape != (h, w, 3) or frame.dtype != np.uint8:
                    raise DatasetError(
                        f"{self._ds.root}: episode {episode_index} camera {camera_key!r} frame {count} is "
                        f"{frame.dtype} {frame.shape}, expected uint8 {(h, w, 3)}"
                    )
                rows[count] = frame
                count += 1
        finally:
            close = getattr(frames, "close", None)
            if close is not None:
                close()
        return count

    def _wait_for_episodes(self, positions: np.ndarray) -> None:
        """Blocks until the given episodes are in the cache; re-raises a decode error."""
        need = len(self.camera_keys)
        with self._decode_cond:
            while True:
                if self._decode_error is not None:
                    raise self._decode_error
                if self._stop.is_set():
                    raise _Stopped()
                if np.all(self._cameras_done[positions] >= need):
                    return
                self._decode_cond.wait(_POLL_S)

    def wait_until_cached(self) -> None:
        """Blocks until every frame of every camera is in the cache (the end of the first pass)."""
        self._check_open()
        self._wait_for_episodes(np.arange(self.episodes.size))

    @property
    def num_cached_frames(self) -> int:
        """Frames (summed over cameras) decoded into the cache so far."""
        return self._num_cached_frames

    # -- stats --------------------------------------------------------------------------------------------------

    @property
    def norm_stats(self) -> dict[str, dict[str, np.ndarray]]:
        """Stats of this loader's episodes only (give it the training split), per episode then aggregated as
        LeRobot does (``jaxact.data.stats``).

        ``observation.state`` and ``action``: LeRobot's per-episode stats of the parquet columns, {"mean", "std",
        "min", "max", "count", "q01" ... "q99"}. Each camera: {"mean", "std", "min", "max", "count"} per channel,
        (3, 1, 1) in [0, 1], over LeRobot's sampled frames and strided pixels of the cache (training resolution),
        by :func:`jaxact.data.stats.image_moments` (exact 256-bin counts; no image quantiles, which normalisation
        never reads). Computed lazily on first access, after the cache is full, on the idle decode threads (so
        the first pass decodes at full speed), then kept."""
        if self._norm_stats is None:
            features = {key: self._ds.features[key] for key in (OBS_STATE, ACTION)}
            per_episode = []
            for position in range(self.episodes.size):
                rows = slice(int(self.episode_starts[position]), int(self.episode_starts[position])
                             + int(self.episode_lengths[position]))
                per_episode.append(
                    compute_episode_stats({OBS_STATE: self._state[rows], ACTION: self._action[rows]}, features)
                )
            if self.camera_keys:
                self.wait_until_cached()
                jobs = [(position, key) for position in range(self.episodes.size) for key in self.camera_keys]
                futures = [self._decode_pool.submit(self._episode_image_stats, *job) for job in jobs]
                for (position, key), future in zip(jobs, futures):
                    per_episode[position][key] = future.result()
            self._norm_stats = aggregate_stats(per_episode)
        return self._norm_stats

    def _episode_image_stats(self, position: int, camera_key: str) -> dict[str, np.ndarray]:
        """Per-channel moments of one camera's cached (T, H, W, 3) uint8 frames of one episode, in [0, 1]."""
        self._check_open()
        start = int(self.episode_starts[position])
        rows = self._cache[camera_key][start:start + int(self.episode_lengths[position])]
        is_depth = bool((self._ds.features[camera_key].get("info") or {}).get("is_depth_map", False))
        return image_moments(rows, is_depth_map=is_depth)

    # -- order and position -------------------------------------------------------------------------------------

    @property
    def steps_per_epoch(self) -> int:
        """Batches in one epoch."""
        batch_size = self.config.batch_size
        if self.config.drop_last:
            return self.num_samples // batch_size
        return -(-self.num_samples // batch_size)

    @property
    def epoch(self) -> int:
        return self._epoch

    def state_dict(self) -> dict[str, int | bool]:
        """Position of the next batch the consumer will get: plain ints, JSON-ready."""
        return {
            "epoch": self._epoch,
            "position": self._position,
            "seed": int(self.config.seed),
            "shuffle": bool(self.config.shuffle),
            "num_samples": self.num_samples,
            "num_episodes": int(self.episodes.size),
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Resume at a ``state_dict()``: the next batches are those the saved run would have yielded next."""
        if self._iterating:
            raise RuntimeError("Loader.load_state_dict: called while an iterator over the loader is active")
        expected = {
            "seed": int(self.config.seed),
            "shuffle": bool(self.config.shuffle),
            "num_samples": self.num_samples,
            "num_episodes": int(self.episodes.size),
        }
        for key in ("epoch", "position", *expected):
            if key not in state:
                raise ValueError(f"Loader.load_state_dict: missing {key!r} (got keys {sorted(state)})")
        for key, value in expected.items():
            if type(value)(state[key]) != value:
                raise ValueError(
                    f"Loader.load_state_dict: saved {key}={state[key]!r} but this loader has {key}={value!r}; "
                    f"resume with the same episodes and config"
                )
        epoch, position = int(state["epoch"]), int(state["position"])
        if epoch < 0 or not 0 <= position <= self.num_samples:
            raise ValueError(
                f"Loader.load_state_dict: epoch={epoch}, position={position} out of range (0 <= position <= "
                f"{self.num_samples})"
            )
        self._epoch, self._position = epoch, position
        self._normalise_position()

    def _normalise_position(self):
        """Moves a position past the epoch's last batch to the start of the next epoch."""
        batch_size = self.config.batch_size
        remaining = self.num_samples - self._position
        if remaining <= 0 or (self.config.drop_last and remaining < batch_size):
            self._epoch += 1
            self._position = 0

    def _schedule(self) -> Iterator[tuple[int, int, np.ndarray]]:
        """(epoch, position after the batch, sample indices) of every batch from the current position on."""
        epoch, position = self._epoch, self._position
        batch_size, num_samples = self.config.batch_size, self.num_samples
        while True:
            order = epoch_permutation(num_samples, self.config.seed, epoch, self.config.shuffle)
            while True:
                remaining = num_samples - position
                if remaining <= 0 or (self.config.drop_last and remaining < batch_size):
                    break
                indices = order[position:position + batch_size]
                position += len(indices)
                yield epoch, position, indices
            epoch, position = epoch + 1, 0
            if not self.config.repeat:
                return

    # -- batches ------------------------------------------------------------------------------------------------

    def _assemble(self, sample_indices: np.ndarray) -> dict[str, np.ndarray]:
        """One batch by vectorised gathers over the loader's columns and the frame cache."""
        if self.camera_keys:
            self._wait_for_episodes(np.unique(self._sample_episode[sample_indices]))
        chunk, is_pad = gather_action_chunks(
            self._action, self._episode_end, sample_indices, self.config.action_horizon
        )
        batch = {
            OBS_STATE: self._state[sample_indices],
            ACTION: chunk,
            ACTION_IS_PAD: is_pad,
        }
        for key in self.camera_keys:
            batch[key] = self._cache[key][sample_indices]
        batch["episode_index"] = self._episode_index[sample_indices]
        batch["frame_index"] = self._frame_index[sample_indices]
        return batch

    def get_batch(self, sample_indices: Sequence[int] | np.ndarray) -> dict[str, np.ndarray]:
        """The batch of the given sample positions (0 <= i < num_samples), assembled now in this thread."""
        self._check_open()
        sample_indices = np.asarray(sample_indices, dtype=np.int64).reshape(-1)
        if sample_indices.size and (sample_indices.min() < 0 or sample_indices.max() >= self.num_samples):
            raise IndexError(f"Loader.get_batch: sample indices must be in [0, {self.num_samples})")
        return self._assemble(sample_indices)

    def __iter__(self) -> Iterator[dict[str, np.ndarray]]:
        """Batches from the current position: to the end of the epoch, or forever with ``repeat=True``."""
        self._check_open()
        return self._iterate()

    def _iterate(self) -> Iterator[dict[str, np.ndarray]]:
        self._check_open()
        if self._iterating:
            raise RuntimeError("Loader: only one active iterator at a time (exhaust or close() the previous one)")
        self._iterating = True
        if self._batch_pool is None:
            self._batch_pool = _WorkerPool(self.config.num_batch_workers, "jaxact-batch")
        schedule = self._schedule()
        in_flight: collections.deque = collections.deque()
        try:
            def top_up():
                while len(in_flight) < self.config.prefetch:
                    item = next(schedule, None)
                    if item is None:
                        return
                    epoch, position, indices = item
                    in_flight.append((epoch, position, self._batch_pool.submit(self._assemble, indices)))

            top_up()
            while in_flight:
                epoch, position, future = in_flight.popleft()
                try:
                    batch = future.result()
                except _Stopped:
                    self._check_open()
                    raise
                top_up()
                self._epoch, self._position = epoch, position
                self._normalise_position()
                yield batch
        finally:
            for _, _, future in in_flight:
                future.cancel()
            self._iterating = False

    # -- lifetime -----------------------------------------------------------------------------------------------

    def _check_open(self):
        if self._closed:
            raise RuntimeError("Loader: used after close()")

    def close(self) -> None:
        """Stops decode and prefetch threads and removes memory-mapped cache files; idempotent."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        with self._decode_cond:
            self._decode_cond.notify_all()
        for pool in (self._decode_pool, self._batch_pool):
            if pool is not None:
                pool.shutdown(timeout_s=10.0)
        self._cache = {}
        for path in self._cache_files:
            try:
                os.remove(path)
            except FileNotFoundError:
                pass
        self._cache_files = []
        _OPEN_LOADERS.discard(self)

    def __enter__(self) -> "Loader":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass

    def __len__(self) -> int:
        return self.steps_per_epoch

    def __repr__(self) -> str:
        return (
            f"Loader({len(self.episodes)} episodes, {self.num_samples} samples, batch_size={self.config.batch_size}, "
            f"cameras={[*self.camera_keys]}, image_hw={[*self._image_hw.values()]}, cache={self.cache_mb:.1f} MB"
            f"{' on ' + self.config.cache_dir if self.config.cache_dir else ' RAM'})"
        )


