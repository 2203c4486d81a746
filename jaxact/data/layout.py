"""Where a LeRobotDataset keeps its files: the path templates and the chunk/file numbering, for reader and writer.

v3.0 (lerobot 0.4+), many episodes per file; each episode's chunk and file indices are read from its metadata
row, never computed:

```
meta/info.json                                            INFO_PATH: fps, features, totals, the two templates
meta/stats.json                                           STATS_PATH
meta/tasks.parquet                                        TASKS_PATH
meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet      EPISODES_PATH (fixed, not in info.json)
data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet               DATA_PATH (info.json "data_path")
videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4     VIDEO_PATH (info.json "video_path")
```

v2.1 / v2.0 (lerobot 0.3.3), one file per episode in chunk ``episode_index // chunks_size``: ``meta/episodes.jsonl``,
``meta/episodes_stats.jsonl``, ``meta/tasks.jsonl``, :data:`V21_DATA_PATH`, :data:`V21_VIDEO_PATH`.

``chunks_size`` is the number of files per chunk folder in v3.0 (episodes per chunk in v2.1); a new file takes the
next file index, or file 0 of the next chunk past ``chunks_size - 1`` (:func:`next_chunk_file`).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

CODEBASE_VERSION = "v3.0"
SUPPORTED_VERSIONS = ("v3.0", "v2.1", "v2.0")

INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
EPISODES_DIR = "meta/episodes"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"

V21_EPISODES_PATH = "meta/episodes.jsonl"
V21_EPISODES_STATS_PATH = "meta/episodes_stats.jsonl"
V21_TASKS_PATH = "meta/tasks.jsonl"
V21_DATA_PATH = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
V21_VIDEO_PATH = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"

DEFAULT_DATA_PATH = {"v3.0": DATA_PATH, "v2.1": V21_DATA_PATH}
DEFAULT_VIDEO_PATH = {"v3.0": VIDEO_PATH, "v2.1": V21_VIDEO_PATH}

DEFAULT_CHUNK_SIZE = 1000
DEFAULT_DATA_FILE_SIZE_IN_MB = 100
DEFAULT_VIDEO_FILE_SIZE_IN_MB = 200

# The writer's private folder: camera frames of the episode being recorded and the journal of a save in progress.
STAGING_DIR = ".staging"

# Files of the layout, as globs relative to the root (what a LeRobot dataset owns; anything else is the user's).
_OWN_FILE_GLOBS = (
    INFO_PATH, STATS_PATH, TASKS_PATH, "meta/episodes/chunk-*/file-*.parquet", "data/chunk-*/file-*.parquet",
    "videos/*/chunk-*/file-*.mp4",
    V21_EPISODES_PATH, V21_EPISODES_STATS_PATH, V21_TASKS_PATH, "data/chunk-*/episode_*.parquet",
    "videos/chunk-*/*/episode_*.mp4",
)
# Temporary files of an interrupted jaxact write (hidden, so that no *.parquet / *.mp4 glob sees them).
_TEMPORARY_FILE_GLOBS = ("meta/.*.tmp", "meta/episodes/chunk-*/.*.tmp", "data/chunk-*/.*.tmp",
                         "videos/*/chunk-*/.*.tmp")


def data_path(chunk_index: int, file_index: int) -> str:
    return DATA_PATH.format(chunk_index=chunk_index, file_index=file_index)


def video_path(video_key: str, chunk_index: int, file_index: int) -> str:
    return VIDEO_PATH.format(video_key=video_key, chunk_index=chunk_index, file_index=file_index)


def episodes_path(chunk_index: int, file_index: int) -> str:
    return EPISODES_PATH.format(chunk_index=chunk_index, file_index=file_index)


def v21_episode_chunk(episode_index: int, chunks_size: int) -> int:
    """v2.1: the chunk folder of an episode's files."""
    return int(episode_index) // int(chunks_size)


def next_chunk_file(chunk_index: int, file_index: int, chunks_size: int) -> tuple[int, int]:
    """LeRobot's ``update_chunk_file_indices``: the next file, or the next chunk's first file."""
    if file_index == chunks_size - 1:
        return chunk_index + 1, 0
    return chunk_index, file_index + 1


def episode_metadata_files(root: Path) -> list[Path]:
    """v3.0 episode metadata parquet files in (chunk, file) order."""
    return sorted((Path(root) / EPISODES_DIR).glob("*/*.parquet"))


def own_files(root: Path) -> Iterator[Path]:
    """The files of the LeRobot dataset at ``root`` (v3.0 or v2.1 layout), nothing else the folder holds."""
    root = Path(root)
    seen = set()
    for pattern in _OWN_FILE_GLOBS:
        for path in sorted(root.glob(pattern)):
            if path.is_file() and path not in seen:
                seen.add(path)
                yield path


def temporary_files(root: Path) -> list[Path]:
    """Hidden ``.*.tmp`` files that an interrupted write left in the layout's folders."""
    root = Path(root)
    return sorted({path for pattern in _TEMPORARY_FILE_GLOBS for path in root.glob(pattern) if path.is_file()})


def own_folders(root: Path) -> list[Path]:
    """The layout's folders, deepest first (what a replaced dataset leaves behind once they are empty)."""
    root = Path(root)
    folders = {*root.glob("meta/episodes/chunk-*"), *root.glob("data/chunk-*"), *root.glob("videos/*/chunk-*"),
               *root.glob("videos/chunk-*/*"), *root.glob("videos/*"), root / EPISODES_DIR, root / "data",
               root / "videos", root / "meta"}
    return sorted((p for p in folders if p.is_dir()), key=lambda p: (-len(p.parts), str(p)))
