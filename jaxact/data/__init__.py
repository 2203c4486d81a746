"""LeRobotDataset I/O (v3.0 and v2.1), the v3.0 writer and the streaming training loader."""

from jaxact.data.errors import DatasetError, DatasetWarning, FrameTimestampError
from jaxact.data.dataset import LeRobotDataset, open_dataset
from jaxact.data.stats import aggregate_stats, compute_episode_stats, load_norm_stats, save_norm_stats
from jaxact.data.writer import DatasetWriter, repair_dataset, so101_features
from jaxact.data import stats
from jaxact.data.loader import CacheBudgetError, Loader, LoaderConfig, split_episodes
