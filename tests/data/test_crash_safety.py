"""A process death at every file operation of save_episode loses nothing that was saved.

crash_driver.py runs each scenario in child processes: one that counts the points of the last save (before every
write, rename, hard link and deletion of ``jaxact.files``, and in the middle of every write), then one per
point k that dies there (``os._exit``). For every k this test checks, in the folder the dead child left:

1. ``open_dataset`` reads it at once, without a repair: the episodes saved before read back identical (values,
   tasks, decoded frames), and the last episode is there exactly when the death came after ``info.json``'s rename,
   the commit point. (While an overwrite replaces the old dataset's files, open_dataset says a save was
   interrupted instead.)
2. ``DatasetWriter.resume`` rolls the save back (every file byte for byte as before it) or, past the commit point,
   keeps it (every file as the uninterrupted run wrote it), and leaves no staging or temporary file.
3. A new episode then saves and reads back after the others, and leaves the saved files as they are.

fsync is turned off here and in the children: a process death keeps the kernel's page cache, so fsync changes
nothing this test can see (it is there for power loss).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

import crash_driver as driver
import jaxact
from jaxact import files
from jaxact.data import DatasetError, DatasetWarning, DatasetWriter, open_dataset

CAMERA = "observation.images.cam"
REPO = Path(jaxact.__file__).resolve().parents[1]


def start_driver(scenario: str, out_dir: Path, old_dataset: Path | None = None) -> subprocess.Popen:
    args = [sys.executable, str(Path(driver.__file__)), scenario, str(out_dir)]
    if old_dataset is not None:
        args.append(str(old_dataset))
    env = {**os.environ, "PYTHONPATH": str(REPO), "OPENBLAS_NUM_THREADS": "1"}
    return subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)


def driver_lines(process: subprocess.Popen):
    """The driver's JSON lines as it prints them (each child's, as soon as it has died)."""
    for line in process.stdout:
        yield json.loads(line)
    process.wait(timeout=60)
    assert process.returncode == 0, process.stderr.read()


@pytest.fixture(scope="module")
def old_dataset(tmp_path_factory) -> Path:
    """A finished dataset in two data and two video files, for the overwrite scenario (the first saved episode
    replaces one of each and must delete the other)."""
    root = tmp_path_factory.mktemp("old") / "dataset"
    with DatasetWriter.create(root, fps=driver.FPS, features=driver.features(), video_codec="h264",
                              data_files_size_in_mb=0.001, video_files_size_in_mb=0.001) as writer:
        for episode in range(2):
            driver.add_episode(writer, episode, 2, "old task")
            writer.save_episode()
    return root


def snapshot(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def read_back(root: Path) -> list[dict]:
    """Every episode of the dataset: its task, its columns and its decoded camera frames."""
    with open_dataset(root) as ds:
        return [{"task": ds.episode_task(e), "state": ds.episode_columns(e)["observation.state"].copy(),
                 "frames": np.stack(list(ds.iter_episode_frames(e, CAMERA)))}
                for e in ds.episode_indices.tolist()]


def assert_same_episodes(found: list[dict], expected: list[dict]) -> None:
    assert len(found) == len(expected)
    for episode, (got, want) in enumerate(zip(found, expected)):
        assert got["task"] == want["task"], episode
        np.testing.assert_array_equal(got["state"], want["state"], err_msg=f"episode {episode}")
        np.testing.assert_array_equal(got["frames"], want["frames"], err_msg=f"episode {episode}")


def commit_point(labels: list[str]) -> int:
    """Index of the point just before info.json's rename: a death at or before it must undo the save."""
    return next(k for k, label in enumerate(labels) if label.startswith("before replace")
                and label.endswith("-> meta/info.json"))


@pytest.mark.parametrize("scenario", driver.SCENARIOS)
def test_a_death_at_any_point_of_a_save_loses_nothing_saved_before(scenario, tmp_path, old_dataset, monkeypatch):
    out_dir = tmp_path / scenario
    process = start_driver(scenario, out_dir, old_dataset if scenario == "overwrite" else None)
    try:
        check_every_point(scenario, out_dir, driver_lines(process), monkeypatch)
    finally:
        process.kill()
        process.wait()


def check_every_point(scenario: str, out_dir: Path, lines, monkeypatch) -> None:
    labels = next(lines)["labels"]
    assert any(label.startswith("half-written") for label in labels) and len(labels) > 15
    commit = commit_point(labels)
    # The folder just before the save (for overwrite: the old dataset and the user's file) and after it.
    before, after = snapshot(out_dir / "before"), snapshot(out_dir / "reference")
    episodes_before, episodes_after = read_back(out_dir / "before"), read_back(out_dir / "reference")
    old_info_gone = next((k for k, label in enumerate(labels) if label == "before remove meta/info.json"), len(labels))
    monkeypatch.setattr(files, "fsync_file", lambda path: None)  # see the module docstring
    monkeypatch.setattr(files, "fsync_folder", lambda path: None)
    checked = []
    for line in lines:
        k, label = line["point"], labels[line["point"]]
        root = out_dir / str(k)
        where = f"death at point {k} ({label})"
        assert line["exit_code"] == driver.DIED, f"{where}: the child exited with {line['exit_code']}"
        committed = k > commit
        # 1. Readable as it is (a DatasetWarning tells of the interrupted save).
        if not committed and k > old_info_gone:  # overwrite: the old dataset's files are being replaced
            with pytest.raises(DatasetError, match="a save_episode was interrupted"):
                open_dataset(root)
        else:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", DatasetWarning)
                assert_same_episodes(read_back(root), episodes_after if committed else episodes_before)
        # 2. resume() rolls back or keeps the save, byte for byte.
        writer = DatasetWriter.resume(root)
        repaired = snapshot(root)
        assert repaired == (after if committed else before), where
        assert not (root / ".staging").exists() and not list(root.rglob(".*.tmp")), where
        # 3. And a new episode saves after the others, in new files: the saved ones keep their bytes.
        driver.add_episode(writer, 7, 2, "lift")
        episode = writer.save_episode()
        writer.finalize()
        rewritten = {"meta/info.json", "meta/stats.json", "meta/tasks.parquet"}
        now = snapshot(root)
        assert {name: now[name] for name in repaired if name not in rewritten} == {
            name: data for name, data in repaired.items() if name not in rewritten}, where
        with open_dataset(root) as ds:
            assert ds.num_episodes == episode + 1 and ds.episode_task(episode) == "lift", where
            np.testing.assert_array_equal(ds.episode_columns(episode)["observation.state"],
                                          [driver.state(7, 0), driver.state(7, 1)])
            assert len(list(ds.iter_episode_frames(episode, CAMERA))) == 2
        checked.append(k)
    assert checked == list(range(len(labels)))


# ------------------------------------------------------------------------------------------------------------
# Folders a save without a journal left (lerobot's, or an older writer's): files renamed up to some point.


@pytest.mark.parametrize("renamed", [
    ("data/chunk-000/file-000.parquet",),
    ("data/chunk-000/file-000.parquet", "meta/tasks.parquet", "meta/episodes/chunk-000/file-000.parquet",
     "meta/stats.json"),
])
def test_what_a_save_without_journal_left_is_read_around_and_trimmed_by_resume(tmp_path, renamed):
    two, three = tmp_path / "two", tmp_path / "three"
    for root, count in ((two, 2), (three, 3)):
        with DatasetWriter.create(root, fps=driver.FPS, features=driver.features(), video_codec="h264") as writer:
            for episode in range(count):
                driver.add_episode(writer, episode, 3, "reach" if episode < 2 else "grasp")
                writer.save_episode()
    saved = read_back(two)
    crashed = tmp_path / "crashed"
    shutil.copytree(two, crashed)
    for name in ("videos/observation.images.cam/chunk-000/file-000.mp4", *renamed):  # the old rename order
        shutil.copyfile(three / name, crashed / name)

    with pytest.warns(DatasetWarning) as caught:
        assert_same_episodes(read_back(crashed), saved)
    messages = [str(w.message) for w in caught]
    assert any("the trace of a save cut off before info.json was written" in m for m in messages)
    assert any("counts 9 frames" in m for m in messages) == ("meta/stats.json" in renamed)
    writer = DatasetWriter.resume(crashed)
    assert writer.num_episodes == 2
    driver.add_episode(writer, 5, 2, "lift")
    writer.save_episode()
    writer.finalize()
    with warnings.catch_warnings():
        warnings.simplefilter("error", DatasetWarning)  # nothing past info.json is left
        found = read_back(crashed)
    assert_same_episodes(found[:2], saved)
    assert found[2]["task"] == "lift" and json.loads((crashed / "meta/info.json").read_text())["total_tasks"] == 2
    # LeRobot reads the data files concatenated in sorted order by row position: `index` must equal it.
    index = np.concatenate([pq.read_table(p, columns=["index"]).column("index").to_numpy()
                            for p in sorted(crashed.glob("data/*/*.parquet"))])
    np.testing.assert_array_equal(index, np.arange(8))
    with open_dataset(crashed) as ds:
        np.testing.assert_array_equal(ds.stats["observation.state"]["count"], [8])
