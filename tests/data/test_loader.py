"""Tests of jaxact.data.loader: episode split, sample order and resume, action chunks, the frame cache, threads.

Most tests run on ``ArrayDataset``, an in-memory stand-in exposing the reader's loader-facing API (frames are
arrays, "decoding" copies them), so order, chunk and thread logic are checked fast and faults can be injected.
The tests at the end run the loader on real LeRobot v3.0 datasets written with ``DatasetWriter`` and compare with
``ds.get`` and with PyAV.
"""

from __future__ import annotations

import json
import mmap
import re
import shutil
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import av
import numpy as np
import pytest

from jaxact.data import open_dataset
from jaxact.data.errors import DatasetError
from jaxact.data.loader import (
    CacheBudgetError,
    Loader,
    LoaderConfig,
    _anonymous_array,
    available_cpus,
    epoch_permutation,
    gather_action_chunks,
    prefault,
    split_episodes,
)
from jaxact.features import ACTION, ACTION_IS_PAD, CAMERA_TOP, CAMERA_WRIST, OBS_STATE

CAMERAS = (CAMERA_TOP, CAMERA_WRIST)
REPO_ROOT = Path(__file__).resolve().parents[2]


class ArrayDataset:
    """Loader-facing dataset API over in-memory arrays (episode_index values 10, 11, ...)."""

    def __init__(self, lengths=(7, 10, 4, 9, 12), hw=(6, 8), cameras=CAMERAS, fail_episode=None, frame_delay_s=0.0):
        self.root = "memory://array-dataset"
        self.fps = 10
        self.camera_keys = tuple(cameras)
        self.episode_indices = np.arange(10, 10 + len(lengths), dtype=np.int64)
        self.episode_lengths = np.asarray(lengths, dtype=np.int64)
        self.fail_episode = fail_episode
        self.frame_delay_s = frame_delay_s
        self.decode_calls = []
        rng = np.random.default_rng(123)
        h, w = hw
        self.features = {
            OBS_STATE: {"dtype": "float32", "shape": [6], "names": None},
            ACTION: {"dtype": "float32", "shape": [6], "names": None},
            **{key: {"dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channels"]}
               for key in self.camera_keys},
        }
        self._columns, self._frames = {}, {}
        for episode_index, length in zip(self.episode_indices.tolist(), lengths):
            self._columns[episode_index] = {
                OBS_STATE: rng.normal(size=(length, 6)).astype(np.float32) * 20 + episode_index,
                ACTION: rng.normal(size=(length, 6)).astype(np.float32) * 30 - episode_index,
                "frame_index": np.arange(length, dtype=np.int64),
                "episode_index": np.full(length, episode_index, dtype=np.int64),
            }
            for key in self.camera_keys:
                self._frames[episode_index, key] = rng.integers(0, 256, (length, h, w, 3), dtype=np.uint8)

    def episode_columns(self, episode_index):
        return {key: value.copy() for key, value in self._columns[int(episode_index)].items()}

    def frames(self, episode_index, camera_key):
        return self._frames[int(episode_index), camera_key]

    def iter_episode_frames(self, episode_index, camera_key, size=None):
        self.decode_calls.append((int(episode_index), camera_key))
        for frame_index, frame in enumerate(self._frames[int(episode_index), camera_key]):
            if self.fail_episode == episode_index and frame_index == 2:
                raise DatasetError(f"{self.root}: episode {episode_index} frame 2 is corrupt (test fault)")
            if self.frame_delay_s:
                time.sleep(self.frame_delay_s)
            yield frame if size is None else nearest_resize(frame, size)


def nearest_resize(frame, size):
    h, w = size
    rows = np.arange(h) * frame.shape[0] // h
    cols = np.arange(w) * frame.shape[1] // w
    return np.ascontiguousarray(frame[rows][:, cols])


def expected_sample(ds, episode_index, frame_index, horizon, size=None):
    """One sample computed the slow, obvious way from the dataset's columns."""
    columns = ds.episode_columns(episode_index)
    length = len(columns[ACTION])
    steps = frame_index + np.arange(horizon)
    sample = {
        OBS_STATE: columns[OBS_STATE][frame_index],
        ACTION: columns[ACTION][np.minimum(steps, length - 1)],
        ACTION_IS_PAD: steps >= length,
    }
    for key in ds.camera_keys:
        frame = ds.frames(episode_index, key)[frame_index]
        sample[key] = frame if size is None else nearest_resize(frame, size)
    return sample


def collect(loader, num_batches=None):
    batches = []
    for batch in loader:
        batches.append(batch)
        if num_batches is not None and len(batches) == num_batches:
            break
    return batches


def assert_batches_equal(left, right):
    assert len(left) == len(right)
    for a, b in zip(left, right):
        assert a.keys() == b.keys()
        for key in a:
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)


def loader_threads():
    return [t for t in threading.enumerate() if t.name.startswith(("jaxact-decode", "jaxact-batch"))]


# ------------------------------------------------------------------------------------------------------------
# split_episodes


def test_split_by_counts_is_disjoint_covering_and_seeded():
    episodes = np.arange(100, 150)
    split = split_episodes(episodes, (40, 5, 5), seed=0)
    assert [len(split[k]) for k in ("train", "val", "test")] == [40, 5, 5]
    union = np.concatenate([split["train"], split["val"], split["test"]])
    np.testing.assert_array_equal(np.sort(union), episodes)
    for key in split:
        assert split[key].dtype == np.int64 and np.all(np.diff(split[key]) > 0)
    again = split_episodes(episodes[::-1], (40, 5, 5), seed=0)  # input order does not matter
    for key in split:
        np.testing.assert_array_equal(split[key], again[key])
    other = split_episodes(episodes, (40, 5, 5), seed=1)
    assert not np.array_equal(split["val"], other["val"]) or not np.array_equal(split["test"], other["test"])


def test_split_by_fractions_rounds_val_and_test():
    split = split_episodes(np.arange(23), (0.8, 0.1, 0.1), seed=3)
    assert [len(split[k]) for k in ("train", "val", "test")] == [19, 2, 2]
    assert not set(split["train"]) & set(split["val"]) and not set(split["val"]) & set(split["test"])


@pytest.mark.parametrize(
    "split, message",
    [((40, 5, 4), "sum to 49, expected the number of episodes, 50"), ((0.5, 0.2, 0.2), "must sum to 1"),
     ((45, 5), "3 entries"), ((50, -1, 1), "non-negative")],
)
def test_split_rejects_bad_split(split, message):
    with pytest.raises(ValueError, match=message):
        split_episodes(np.arange(50), split, seed=0)


@pytest.mark.parametrize("episodes, split, message", [
    (2, (0.8, 0.2, 0.0), "val fraction 0.2 of 2 episodes rounds to 0 episodes"),
    (4, (0.8, 0.1, 0.1), "val fraction 0.1 of 4 episodes rounds to 0 episodes"),
    (10, (0.86, 0.1, 0.04), "test fraction 0.04 of 10 episodes rounds to 0 episodes"),
])
def test_split_refuses_a_fraction_that_rounds_to_no_episodes(episodes, split, message):
    with pytest.raises(ValueError, match=re.escape(message) + ".*counts"):
        split_episodes(np.arange(episodes), split, seed=0)
    assert [len(v) for v in split_episodes(np.arange(episodes), (episodes - 1, 1, 0)).values()] == [episodes - 1, 1, 0]


def test_split_rejects_repeated_episodes():
    with pytest.raises(ValueError, match="repeated"):
        split_episodes([1, 2, 2], (1, 1, 1))


# ------------------------------------------------------------------------------------------------------------
# Pure order and chunk functions


def test_epoch_permutation_depends_on_seed_and_epoch_only():
    first = epoch_permutation(50, seed=7, epoch=3)
    np.testing.assert_array_equal(np.sort(first), np.arange(50))
    np.testing.assert_array_equal(first, epoch_permutation(50, seed=7, epoch=3))
    assert not np.array_equal(first, epoch_permutation(50, seed=7, epoch=4))
    assert not np.array_equal(first, epoch_permutation(50, seed=8, epoch=3))
    np.testing.assert_array_equal(epoch_permutation(5, seed=7, epoch=3, shuffle=False), np.arange(5))


def test_gather_action_chunks_pads_with_the_episode_last_action():
    # Two episodes: samples 0..3 and 4..5.
    actions = np.arange(12, dtype=np.float32).reshape(6, 2)
    episode_end = np.array([4, 4, 4, 4, 6, 6])
    chunk, is_pad = gather_action_chunks(actions, episode_end, np.array([0, 2, 5]), horizon=3)
    np.testing.assert_array_equal(chunk[0], actions[[0, 1, 2]])
    np.testing.assert_array_equal(chunk[1], actions[[2, 3, 3]])
    np.testing.assert_array_equal(chunk[2], actions[[5, 5, 5]])
    np.testing.assert_array_equal(is_pad, [[False, False, False], [False, False, True], [False, True, True]])


# ------------------------------------------------------------------------------------------------------------
# Loader on the in-memory dataset


def test_config_validation_names_the_field():
    with pytest.raises(ValueError, match="batch_size"):
        LoaderConfig(batch_size=0)
    with pytest.raises(ValueError, match="image_size"):
        LoaderConfig(image_size=(224,))
    config = LoaderConfig(image_size=[4, 5], cache_dir=None)
    assert config.image_size == (4, 5)
    assert LoaderConfig(**json.loads(json.dumps(config.to_dict()))) == config


def test_one_epoch_yields_every_sample_once_with_correct_contents():
    ds = ArrayDataset()
    config = LoaderConfig(batch_size=4, action_horizon=5, drop_last=False, seed=1, num_decode_workers=2)
    with Loader(ds, config) as loader:
        batches = collect(loader)
        assert len(batches) == loader.steps_per_epoch == -(-42 // 4)
    seen = []
    for batch in batches:
        size = len(batch["episode_index"])
        assert batch[OBS_STATE].shape == (size, 6) and batch[OBS_STATE].dtype == np.float32
        assert batch[ACTION].shape == (size, 5, 6) and batch[ACTION].dtype == np.float32
        assert batch[ACTION_IS_PAD].shape == (size, 5) and batch[ACTION_IS_PAD].dtype == np.bool_
        for key in CAMERAS:
            assert batch[key].shape == (size, 6, 8, 3) and batch[key].dtype == np.uint8
        for row, (episode_index, frame_index) in enumerate(zip(batch["episode_index"], batch["frame_index"])):
            seen.append((int(episode_index), int(frame_index)))
            expected = expected_sample(ds, episode_index, frame_index, horizon=5)
            for key, value in expected.items():
                np.testing.assert_array_equal(batch[key][row], value, err_msg=key)
    everything = [(e, f) for e, n in zip(ds.episode_indices.tolist(), ds.episode_lengths.tolist()) for f in range(n)]
    assert sorted(seen) == everything
    assert seen != everything  # shuffled
    assert sorted(ds.decode_calls) == sorted((e, k) for e in ds.episode_indices.tolist() for k in CAMERAS)


def test_epochs_reshuffle_and_each_episode_is_decoded_once():
    ds = ArrayDataset()
    config = LoaderConfig(batch_size=5, action_horizon=3, seed=0, repeat=True)
    with Loader(ds, config) as loader:
        assert loader.steps_per_epoch == 42 // 5
        batches = collect(loader, num_batches=3 * loader.steps_per_epoch)
        assert loader.state_dict()["epoch"] == 3 and loader.state_dict()["position"] == 0
    assert len(ds.decode_calls) == len(ds.episode_indices) * len(CAMERAS)
    orders = [np.concatenate([b["episode_index"] * 100 + b["frame_index"] for b in batches[i * 8:(i + 1) * 8]])
              for i in range(3)]
    assert len(set(orders[0].tolist())) == 40 and not np.array_equal(orders[0], orders[1])


def test_without_shuffle_the_order_is_the_episodes_frame_order():
    ds = ArrayDataset(lengths=(3, 4))
    config = LoaderConfig(batch_size=2, action_horizon=2, shuffle=False, drop_last=False)
    with Loader(ds, config) as loader:
        batches = collect(loader)
    order = [(int(e), int(f)) for b in batches for e, f in zip(b["episode_index"], b["frame_index"])]
    assert order == [(10, 0), (10, 1), (10, 2), (11, 0), (11, 1), (11, 2), (11, 3)]
    assert [len(b["frame_index"]) for b in batches] == [2, 2, 2, 1]


def test_episodes_argument_restricts_samples_and_rejects_unknown_episodes():
    ds = ArrayDataset()
    with Loader(ds, LoaderConfig(batch_size=3, action_horizon=2, drop_last=False), episodes=[13, 11]) as loader:
        assert loader.num_samples == 10 + 9
        episodes = np.concatenate([b["episode_index"] for b in collect(loader)])
        assert sorted(set(episodes.tolist())) == [11, 13]
    with pytest.raises(DatasetError, match=r"episodes \[99\] are not in the dataset"):
        Loader(ds, LoaderConfig(), episodes=[11, 99])


def test_resize_to_image_size_goes_through_the_reader():
    ds = ArrayDataset()
    with Loader(ds, LoaderConfig(batch_size=4, action_horizon=2, image_size=(3, 5))) as loader:
        batch = next(iter(loader))
    for row in range(4):
        expected = expected_sample(ds, batch["episode_index"][row], batch["frame_index"][row], 2, size=(3, 5))
        for key in CAMERAS:
            np.testing.assert_array_equal(batch[key][row], expected[key])


def test_resume_mid_epoch_yields_exactly_the_remaining_batches():
    ds = ArrayDataset()
    config = LoaderConfig(batch_size=4, action_horizon=6, seed=5, repeat=True, prefetch=3)
    with Loader(ds, config) as loader:
        uninterrupted = collect(loader, num_batches=25)  # crosses two epoch boundaries (10 batches per epoch)
    with Loader(ds, config) as loader:
        collect(loader, num_batches=13)
        saved = json.loads(json.dumps(loader.state_dict()))
    assert saved["epoch"] == 1 and saved["position"] == 12
    with Loader(ds, config) as resumed:
        resumed.load_state_dict(saved)
        rest = collect(resumed, num_batches=12)
    assert_batches_equal(rest, uninterrupted[13:])


def test_breaking_out_of_a_loop_keeps_the_position():
    ds = ArrayDataset()
    config = LoaderConfig(batch_size=4, action_horizon=2, seed=2)
    with Loader(ds, config) as loader:
        whole_epoch = collect(loader)
    with Loader(ds, config) as loader:
        head = collect(loader, num_batches=4)
        tail = collect(loader)  # the rest of the same epoch
    assert_batches_equal(head + tail, whole_epoch)


def test_evaluation_pattern_puts_the_loader_back_where_it_was():
    ds = ArrayDataset()
    with Loader(ds, LoaderConfig(batch_size=4, action_horizon=2, seed=3)) as loader:
        first = []
        for _ in range(2):  # as jaxact.models.train.evaluate does: remember, read some batches, close, restore
            position = loader.state_dict()
            iterator = iter(loader)
            first.append(next(iterator))
            iterator.close()
            loader.load_state_dict(position)
        assert_batches_equal(first[:1], first[1:])
        unstarted = iter(loader)
        unstarted.close()
        loader.load_state_dict(position)
        active = iter(loader)
        next(active)
        with pytest.raises(RuntimeError, match="only one active iterator"):
            next(iter(loader))
        with pytest.raises(RuntimeError, match="while an iterator"):
            loader.load_state_dict(position)


def test_an_epoch_without_a_full_batch_is_refused():
    ds = ArrayDataset(lengths=(3, 4))
    with pytest.raises(ValueError, match="batch_size=8 with drop_last=True leaves no batch in an epoch of 7 samples"):
        Loader(ds, LoaderConfig(batch_size=8, repeat=True))
    with Loader(ds, LoaderConfig(batch_size=8, drop_last=False, action_horizon=2)) as loader:
        assert [len(b["frame_index"]) for b in collect(loader)] == [7]


def test_load_state_dict_rejects_a_different_run():
    ds = ArrayDataset()
    with Loader(ds, LoaderConfig(batch_size=4, seed=1)) as loader:
        state = loader.state_dict()
    with Loader(ds, LoaderConfig(batch_size=4, seed=2)) as other:
        with pytest.raises(ValueError, match="saved seed=1 but this loader has seed=2"):
            other.load_state_dict(state)
    with Loader(ds, LoaderConfig(batch_size=4, seed=1), episodes=[10, 11]) as fewer:
        with pytest.raises(ValueError, match="num_samples"):
            fewer.load_state_dict(state)
        with pytest.raises(ValueError, match="missing 'position'"):
            fewer.load_state_dict({"epoch": 0})


def test_norm_stats_come_from_the_loader_episodes_only():
    ds = ArrayDataset(hw=(6, 8))
    train = np.array([10, 12, 14])
    with Loader(ds, LoaderConfig(batch_size=2, action_horizon=2), episodes=train) as loader:
        stats = loader.norm_stats
    for key in (OBS_STATE, ACTION):
        values = np.concatenate([ds.episode_columns(e)[key] for e in train]).astype(np.float64)
        np.testing.assert_allclose(stats[key]["mean"], values.mean(0), rtol=1e-5)
        np.testing.assert_allclose(stats[key]["std"], values.std(0), rtol=1e-4)
        np.testing.assert_array_equal(stats[key]["min"], values.min(0))
        np.testing.assert_array_equal(stats[key]["max"], values.max(0))
        assert stats[key]["count"].tolist() == [len(values)]
    for key in CAMERAS:  # every frame is sampled below 100 frames per episode
        pixels = np.concatenate([ds.frames(e, key) for e in train]).reshape(-1, 3) / 255.0
        assert stats[key]["mean"].shape == (3, 1, 1)
        # Exact moments (256-bin counts), pooled over episodes in float64.
        np.testing.assert_allclose(stats[key]["mean"].ravel(), pixels.mean(0), rtol=1e-12)
        np.testing.assert_allclose(stats[key]["std"].ravel(), pixels.std(0), rtol=1e-10)
        np.testing.assert_allclose(stats[key]["min"].ravel(), pixels.min(0))
        np.testing.assert_allclose(stats[key]["max"].ravel(), pixels.max(0))
        assert sorted(stats[key]) == ["count", "max", "mean", "min", "std"]  # no image quantiles
    assert {"q01", "q50", "q99"} <= set(stats[OBS_STATE]) and {"q01", "q99"} <= set(stats[ACTION])
    everything = np.concatenate([ds.episode_columns(e)[OBS_STATE] for e in ds.episode_indices])
    assert not np.allclose(stats[OBS_STATE]["mean"], everything.mean(0), rtol=1e-3)


class IntoArrayDataset(ArrayDataset):
    """ArrayDataset with the reader's fast path: frames written into the caller's rows, threads recorded."""

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.threads_seen = []

    def decode_episode_frames(self, episode_index, camera_key, out, *, size=None, threads=None, stop=None):
        self.threads_seen.append(threads)
        count = 0
        for frame in self.iter_episode_frames(episode_index, camera_key, size=size):
            if stop is not None and stop():
                break
            out[count] = frame
            count += 1
        return count


@pytest.mark.parametrize("workers", [1, 2, 64])
def test_cache_fill_uses_decode_episode_frames_with_threads_that_fill_the_cores(workers):
    ds = IntoArrayDataset()
    with Loader(ds, LoaderConfig(batch_size=4, action_horizon=3, num_decode_workers=workers)) as loader:
        loader.wait_until_cached()
        batch = loader.get_batch(np.arange(loader.num_samples))
    jobs = len(ds.episode_indices) * len(ds.camera_keys)
    assert len(ds.threads_seen) == jobs and len(ds.decode_calls) == jobs  # each (episode, camera) once
    assert set(ds.threads_seen) == {max(1, available_cpus() // min(workers, jobs))}
    for row, (episode, frame) in enumerate(zip(batch["episode_index"], batch["frame_index"])):
        for key in ds.camera_keys:
            np.testing.assert_array_equal(batch[key][row], ds.frames(episode, key)[frame])


@pytest.mark.parametrize("decoder_threads, expected", [(0, None), (3, 3)])
def test_decoder_threads_can_be_ffmpegs_default_or_fixed(decoder_threads, expected):
    ds = IntoArrayDataset()
    config = LoaderConfig(batch_size=4, num_decode_workers=2, decoder_threads=decoder_threads)
    with Loader(ds, config) as loader:
        loader.wait_until_cached()
    assert set(ds.threads_seen) == {expected}
    assert LoaderConfig(**config.to_dict()) == config
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="decoder_threads must be None"):
            LoaderConfig(decoder_threads=bad)


def test_prefault_keeps_the_contents_of_any_slice():
    cache = _anonymous_array((5, 7, 9, 3))
    assert cache.flags.writeable and not cache.any() and cache.ctypes.data % mmap.PAGESIZE == 0
    cache[:] = np.arange(cache.size, dtype=np.int64).reshape(cache.shape) % 251
    before = cache.copy()
    for rows in (cache[1:3], cache[4:], cache):  # unaligned starts: the page below is populated, not written
        prefault(rows)
    np.testing.assert_array_equal(cache, before)
    assert prefault(cache[:, :, ::2]) is False  # not contiguous: nothing done


def test_memory_mapped_cache_gives_identical_batches_and_is_removed_at_close(tmp_path):
    ds = ArrayDataset()
    config = LoaderConfig(batch_size=4, action_horizon=3, seed=9)
    with Loader(ds, config) as loader:
        in_ram = collect(loader)
    mapped_config = LoaderConfig(batch_size=4, action_horizon=3, seed=9, cache_dir=str(tmp_path / "cache"),
                                 cache_budget_mb=0)
    with Loader(ds, mapped_config) as loader:
        files = sorted((tmp_path / "cache").iterdir())
        assert len(files) == 2 and all(f.stat().st_size == 42 * 6 * 8 * 3 for f in files)
        mapped = collect(loader)
    assert_batches_equal(mapped, in_ram)
    assert list((tmp_path / "cache").iterdir()) == []


def test_cache_over_budget_is_refused_naming_the_megabytes():
    ds = ArrayDataset(lengths=(3, 4), hw=(480, 640))
    needed_mb = 7 * 480 * 640 * 3 * 2 / 2**20
    with pytest.raises(CacheBudgetError, match=rf"needs {needed_mb:.1f} MB .*cache_budget_mb=10"):
        Loader(ds, LoaderConfig(batch_size=2, cache_budget_mb=10))
    with Loader(ds, LoaderConfig(batch_size=2, image_size=(24, 32), cache_budget_mb=10)) as loader:
        assert loader.cache_mb == 7 * 24 * 32 * 3 * 2 / 2**20
    assert ds.decode_calls == [] and loader_threads() == []


def test_memory_mapped_cache_is_refused_when_the_disk_is_too_small(tmp_path, monkeypatch):
    ds = ArrayDataset()
    needed_mb = 42 * 6 * 8 * 3 * 2 / 2**20
    free = shutil.disk_usage(tmp_path)._replace(free=int(needed_mb * 2**20) - 1)
    monkeypatch.setattr("jaxact.data.loader.shutil.disk_usage", lambda path: free)
    with pytest.raises(CacheBudgetError, match=rf"needs {needed_mb:.1f} MB .* but {tmp_path} has"):
        Loader(ds, LoaderConfig(cache_dir=str(tmp_path)))
    assert list(tmp_path.iterdir()) == [] and loader_threads() == []
    (tmp_path / "a_file").write_text("x")
    with pytest.raises(ValueError, match="a_file' exists and is not a folder"):
        Loader(ds, LoaderConfig(cache_dir=str(tmp_path / "a_file")))


def test_decode_worker_error_is_reraised_in_the_consumer():
    ds = ArrayDataset(fail_episode=12)
    with Loader(ds, LoaderConfig(batch_size=4, action_horizon=2, num_decode_workers=2)) as loader:
        with pytest.raises(DatasetError, match="episode 12 frame 2 is corrupt"):
            collect(loader)
        with pytest.raises(DatasetError, match="episode 12 frame 2 is corrupt"):
            loader.norm_stats


def test_batch_worker_error_is_reraised_in_the_consumer(monkeypatch):
    ds = ArrayDataset()
    with Loader(ds, LoaderConfig(batch_size=4, action_horizon=2)) as loader:
        calls = []

        def failing_gather(*args):
            calls.append(threading.current_thread().name)
            raise FloatingPointError("gather failed in a worker")

        monkeypatch.setattr("jaxact.data.loader.gather_action_chunks", failing_gather)
        with pytest.raises(FloatingPointError, match="gather failed in a worker"):
            collect(loader)
    assert calls and all(name.startswith("jaxact-batch") for name in calls)


def test_close_stops_every_thread_and_refuses_further_use():
    ds = ArrayDataset(frame_delay_s=0.01)
    loader = Loader(ds, LoaderConfig(batch_size=4, action_horizon=2, num_decode_workers=2))
    iterator = iter(loader)
    assert loader_threads()
    loader.close()
    assert loader_threads() == []
    with pytest.raises(RuntimeError, match="after close"):
        next(iterator)
    with pytest.raises(RuntimeError, match="after close"):
        iter(loader)


def test_interpreter_exits_promptly_with_an_unclosed_loader(tmp_path):
    script = tmp_path / "unclosed.py"
    script.write_text(textwrap.dedent(f"""
        import sys
        sys.path[:0] = [{str(REPO_ROOT)!r}, {str(Path(__file__).parent)!r}]
        from test_loader import ArrayDataset
        from jaxact.data.loader import Loader, LoaderConfig
        config = LoaderConfig(batch_size=2, action_horizon=2, shuffle=False, num_decode_workers=2)
        loader = Loader(ArrayDataset(frame_delay_s=0.2), config)
        batch = next(iter(loader))  # decode and batch threads are running now
        print("started", batch["frame_index"].tolist(), flush=True)
    """))
    start = time.perf_counter()
    result = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=60)
    elapsed = time.perf_counter() - start
    assert result.returncode == 0, result.stderr
    assert "started [0, 1]" in result.stdout
    # Decoding everything would take 42 frames x 2 cameras x 0.2 s / workers; exit must not wait for it.
    assert elapsed < 8.0


# ------------------------------------------------------------------------------------------------------------
# Loader on real datasets: LeRobot 0.6.1 / 0.3.3 fixtures (with the items lerobot itself returned) and A's tiny_v3.

FIXTURES = REPO_ROOT / "tests" / "fixtures" / "datasets"
GOLDEN_DATASETS = ("lerobot06_v30_av1", "lerobot06_v30_h264", "lerobot06_v30_images", "lerobot06_v30_rollover",
                   "lerobot03_v21")


def global_index(ds, episode_index, frame_index):
    starts = np.concatenate([[0], np.cumsum(ds.episode_lengths)[:-1]])
    return int(starts[np.searchsorted(ds.episode_indices, episode_index)] + frame_index)


@pytest.mark.parametrize("name", GOLDEN_DATASETS)
def test_batches_equal_lerobot_items_and_ds_get(name):
    ds = open_dataset(FIXTURES / name)
    golden = np.load(FIXTURES / name / "golden_items.npz")
    horizon = golden[ACTION].shape[1]
    config = LoaderConfig(batch_size=5, action_horizon=horizon, drop_last=False, seed=4, num_decode_workers=2)
    with Loader(ds, config) as loader:
        batches = collect(loader)
    seen = set()
    for batch in batches:
        for row in range(len(batch["frame_index"])):
            index = global_index(ds, batch["episode_index"][row], batch["frame_index"][row])
            seen.add(index)
            item = ds.get(index, action_horizon=horizon)
            for key in (OBS_STATE, ACTION, ACTION_IS_PAD, "episode_index", "frame_index", *ds.camera_keys):
                np.testing.assert_array_equal(batch[key][row], golden[key][index], err_msg=f"{key} vs lerobot")
                np.testing.assert_array_equal(batch[key][row], item[key], err_msg=f"{key} vs ds.get")
    assert seen == set(range(ds.num_frames))
    assert golden[ACTION_IS_PAD].any()  # the fixture does reach past episode ends


def test_chunks_longer_than_an_episode_equal_ds_get():
    ds = open_dataset(FIXTURES / "lerobot06_v30_av1")
    horizon = 25  # longer than every episode (12, 17, 9 frames)
    with Loader(ds, LoaderConfig(batch_size=38, action_horizon=horizon, shuffle=False)) as loader:
        batch = loader.get_batch(np.arange(ds.num_frames))
        assert len(loader) == loader.steps_per_epoch == 1
    for index in range(ds.num_frames):
        item = ds.get(index, action_horizon=horizon)
        np.testing.assert_array_equal(batch[ACTION][index], item[ACTION])
        np.testing.assert_array_equal(batch[ACTION_IS_PAD][index], item[ACTION_IS_PAD])
    assert batch[ACTION_IS_PAD][:, -1].all() and not batch[ACTION_IS_PAD][:, 0].any()


def test_resized_images_equal_pyav_resize_of_the_same_frames():
    root = FIXTURES / "lerobot06_v30_av1"  # one mp4 per camera holding the episodes in order
    ds = open_dataset(root)
    height, width = 20, 36
    resized = {}
    for key in ds.camera_keys:
        with av.open(str(root / "videos" / key / "chunk-000" / "file-000.mp4")) as container:
            frames = [f.to_ndarray(format="rgb24", width=width, height=height) for f in container.decode(video=0)]
        assert len(frames) == ds.num_frames
        resized[key] = np.stack(frames)
    config = LoaderConfig(batch_size=4, action_horizon=2, image_size=(height, width), drop_last=False)
    with Loader(ds, config) as loader:
        batches = collect(loader)
    for batch in batches:
        for key in ds.camera_keys:
            assert batch[key].shape[1:] == (height, width, 3)
            indices = [global_index(ds, e, f) for e, f in zip(batch["episode_index"], batch["frame_index"])]
            np.testing.assert_array_equal(batch[key], resized[key][indices], err_msg=key)


def test_norm_stats_of_the_training_split_on_a_real_dataset():
    ds = open_dataset(FIXTURES / "lerobot06_v30_av1")
    split = split_episodes(ds.episode_indices, (1, 1, 1), seed=0)
    train = split["train"]
    size = (24, 32)
    with Loader(ds, LoaderConfig(batch_size=2, action_horizon=3, image_size=size), episodes=train) as loader:
        stats = loader.norm_stats
    for key in (OBS_STATE, ACTION):
        values = np.concatenate([ds.episode_columns(e)[key] for e in train]).astype(np.float64)
        np.testing.assert_allclose(stats[key]["mean"], values.mean(0), rtol=1e-6)
        np.testing.assert_allclose(stats[key]["std"], values.std(0), rtol=1e-5, atol=1e-6)
        np.testing.assert_array_equal(stats[key]["min"], values.min(0))
        np.testing.assert_array_equal(stats[key]["max"], values.max(0))
    for key in ds.camera_keys:
        pixels = np.concatenate(
            [np.stack(list(ds.iter_episode_frames(e, key, size=size))) for e in train]
        ).reshape(-1, 3) / 255.0
        # Exact (integer sums), where LeRobot's float32 mean of squares is ~1e-4 off for a channel of small spread.
        np.testing.assert_allclose(stats[key]["mean"].ravel(), pixels.mean(0), rtol=1e-12)
        np.testing.assert_allclose(stats[key]["std"].ravel(), pixels.std(0), rtol=1e-10)
        np.testing.assert_allclose(stats[key]["min"].ravel(), pixels.min(0))
        np.testing.assert_allclose(stats[key]["max"].ravel(), pixels.max(0))


def test_train_and_val_loaders_of_a_split_never_share_an_episode(tiny_v3, tmp_path):
    ds = open_dataset(tiny_v3)
    split = split_episodes(ds.episode_indices, (1, 1, 1), seed=1)
    config = LoaderConfig(batch_size=2, action_horizon=4, drop_last=False, cache_dir=str(tmp_path))
    episodes_seen = {}
    for name in ("train", "val"):
        with Loader(ds, config, episodes=split[name]) as loader:
            batches = collect(loader)
            episodes_seen[name] = {int(e) for b in batches for e in b["episode_index"]}
            assert sum(len(b["frame_index"]) for b in batches) == ds.episode_length(int(split[name][0]))
    assert episodes_seen == {"train": {int(split["train"][0])}, "val": {int(split["val"][0])}}
