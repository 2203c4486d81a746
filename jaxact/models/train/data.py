"""Dataset wiring for training: a LeRobotDataset folder -> its episode split and the train / val ``Loader``s."""

from __future__ import annotations

import os

__all__ = ["dataset_loaders"]


def dataset_loaders(
    root: str | os.PathLike,
    *,
    batch_size: int,
    action_horizon: int,
    image_size: tuple[int, int] | None,
    split: tuple[float, float, float] = (0.8, 0.1, 0.1),
    seed: int = 0,
    cache_dir: str | None = None,
    cache_budget_mb: float = 8192.0,
):
    """(dataset, {"train","val","test"} episode arrays, train Loader, val Loader or None) for a LeRobotDataset.

    The train loader repeats forever (step-based training, ``drop_last``, shuffled, seeded); the val loader
    makes one ordered pass over the validation episodes per iteration. Norm stats: ``train_loader.norm_stats``
    (training episodes only). Close both loaders when done.
    """
    import jaxact.data as jd

    ds = jd.open_dataset(root)
    episodes = jd.split_episodes(ds.episode_indices, split, seed=seed)
    common = dict(action_horizon=action_horizon, image_size=image_size, cache_dir=cache_dir,
                  cache_budget_mb=cache_budget_mb)
    train = jd.Loader(ds, jd.LoaderConfig(batch_size=batch_size, seed=seed, shuffle=True, drop_last=True,
                                          repeat=True, **common), episodes=episodes["train"])
    val = None
    if episodes["val"].size:
        val = jd.Loader(ds, jd.LoaderConfig(batch_size=batch_size, seed=seed, shuffle=False, drop_last=False,
                                            repeat=False, **common), episodes=episodes["val"])
    return ds, episodes, train, val
