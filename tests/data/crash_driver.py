"""Kill a DatasetWriter at each file operation of one save_episode: the child-process half of test_crash_safety.py.

    python crash_driver.py SCENARIO OUT_DIR [OLD_DATASET]

Every change the writer makes to the disk goes through ``jaxact.files`` (``write_new``, ``replace``,
``link``, ``remove``, ``remove_tree``). A point is the moment before one of those calls, or the middle of a
``write_new`` (its temporary file cut to half its bytes, as a process dying mid-write leaves it). The driver
first runs the scenario in a child that only counts the points of the last save (``OUT_DIR/reference`` is then
the finished dataset and ``OUT_DIR/before`` a copy of it before that save), then, for each point k, a fresh child
(forked from this driver, which imports jaxact but starts no thread) that runs the same scenario in ``OUT_DIR/<k>``
and calls ``os._exit(DIED)`` at point k. It prints one JSON line ``{"labels": [...]}``, then one
``{"point": k, "exit_code": c}`` line as each child ends.

Scenarios (one video camera, so that the operations come in one order):

- ``append``: episode 0 saved, then episode 1 (a new task): its frames appended to a copy of the camera's mp4, a
  new data file (``data_files_size_in_mb`` is tiny), and the episodes, tasks, stats and info files rewritten; the
  points are those of episode 1's save.
- ``overwrite``: ``OLD_DATASET`` (a finished dataset) copied to the folder with a user file beside it, then
  ``DatasetWriter.create(overwrite=True)`` and the first episode's save, which replaces the old dataset's files
  and deletes the rest of them.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
from pathlib import Path

import numpy as np

DIED = 86
FPS = 5
SIZE = 16
LENGTHS = (3, 2)
TASKS = ("reach", "grasp")
USER_FILE = "notes.txt"
SCENARIOS = ("append", "overwrite")


def features() -> dict:
    return {
        "observation.state": {"dtype": "float32", "shape": [2], "names": ["a", "b"]},
        "observation.images.cam": {"dtype": "video", "shape": [SIZE, SIZE, 3], "names": ["height", "width", "channels"]},
    }


def state(episode: int, t: int) -> np.ndarray:
    return np.array([100 * episode + t, -t / 4], np.float32)


def image(episode: int, t: int) -> np.ndarray:
    return np.full((SIZE, SIZE, 3), (20 + 60 * episode + 20 * t) % 256, np.uint8)


def add_episode(writer, episode: int, length: int, task: str) -> None:
    for t in range(length):
        writer.add_frame({"observation.state": state(episode, t), "observation.images.cam": image(episode, t)},
                         task=task)


def run(scenario: str, root: Path, old_dataset: Path | None, arm, before: Path | None = None) -> None:
    """Record the scenario in ``root``; ``arm()`` is called just before the save whose points count."""
    from jaxact.data import DatasetWriter

    if scenario == "overwrite":
        shutil.copytree(old_dataset, root)
        (root / USER_FILE).write_text("the user's own file")
        writer = DatasetWriter.create(root, fps=FPS, features=features(), overwrite=True, video_codec="h264")
        episodes = [0]
    else:
        writer = DatasetWriter.create(root, fps=FPS, features=features(), video_codec="h264",
                                      data_files_size_in_mb=0.001)
        episodes = [0, 1]
    for episode in episodes[:-1]:
        add_episode(writer, episode, LENGTHS[episode], TASKS[episode])
        writer.save_episode()
    last = episodes[-1]
    add_episode(writer, last, LENGTHS[last], TASKS[last])
    if before is not None:
        shutil.copytree(root, before, ignore=shutil.ignore_patterns(".staging"))
    arm()
    writer.save_episode()
    writer.finalize()


def install_points(root: Path, die_at: int | None, labels: list[str]):
    """Wrap the file operations of jaxact.files: count each point, die at ``die_at``."""
    from jaxact import files

    armed = {"on": False}

    def point(label: str, cut: Path | None = None) -> None:
        if not armed["on"]:
            return
        labels.append(label)
        if len(labels) - 1 == die_at:
            if cut is not None:
                os.truncate(cut, cut.stat().st_size // 2)
            os._exit(DIED)

    def name(path) -> str:
        return Path(os.path.relpath(path, root)).as_posix()

    real = {op: getattr(files, op) for op in ("write_new", "replace", "link", "remove", "remove_tree")}
    # A process death keeps what the kernel has cached: fsync changes nothing such a test can see (it is there
    # for power loss), and it costs ~10 ms per call on this kind of disk.
    files.fsync_file = files.fsync_folder = lambda path: None

    def write_new(path, write, **kwargs):
        point(f"before write_new {name(path)}")

        def write_then_maybe_die(tmp):
            write(tmp)
            point(f"half-written {name(path)}", cut=tmp)

        return real["write_new"](path, write_then_maybe_die, **kwargs)

    def replace(src, dst, **kwargs):
        point(f"before replace {name(src)} -> {name(dst)}")
        real["replace"](src, dst, **kwargs)

    def link(src, dst):
        point(f"before link {name(src)} -> {name(dst)}")
        real["link"](src, dst)

    def remove(path, **kwargs):
        point(f"before remove {name(path)}")
        real["remove"](path, **kwargs)

    def remove_tree(path):
        point(f"before remove_tree {name(path)}")
        real["remove_tree"](path)

    for op, wrapper in (("write_new", write_new), ("replace", replace), ("link", link), ("remove", remove),
                        ("remove_tree", remove_tree)):
        setattr(files, op, wrapper)
    return lambda: armed.update(on=True)


def child(scenario: str, root: Path, old_dataset: Path | None, die_at: int | None, labels_path: Path | None,
          before: Path | None = None) -> None:
    labels: list[str] = []
    arm = install_points(root, die_at, labels)
    run(scenario, root, old_dataset, arm, before)
    if labels_path is not None:
        labels_path.write_text(json.dumps(labels))
    os._exit(0)


def fork(target, *args) -> int:
    pid = os.fork()
    if pid == 0:
        try:
            target(*args)
        except BaseException:  # a Python error in the child: report it, never return into the driver
            import traceback

            traceback.print_exc()
            os._exit(3)
        os._exit(0)
    _, status = os.waitpid(pid, 0)
    return os.waitstatus_to_exitcode(status)


def main(argv: list[str]) -> int:
    scenario, out_dir = argv[0], Path(argv[1])
    old_dataset = Path(argv[2]) if len(argv) > 2 else None
    import numpy.ma  # noqa: F401  (imported here once, not in every child: the statistics use it)

    import jaxact.data  # noqa: F401

    out_dir.mkdir(parents=True, exist_ok=True)
    labels_path = out_dir / "labels.json"
    code = fork(child, scenario, out_dir / "reference", old_dataset, None, labels_path, out_dir / "before")
    if code != 0:
        print(json.dumps({"error": f"the counting run exited with {code}"}), flush=True)
        return 1
    labels = json.loads(labels_path.read_text())
    print(json.dumps({"labels": labels}), flush=True)
    for k in range(len(labels)):  # one line per child as it ends, so that the test checks it meanwhile
        print(json.dumps({"point": k, "exit_code": fork(child, scenario, out_dir / str(k), old_dataset, k, None)}),
              flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
