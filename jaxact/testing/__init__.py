"""Test and smoke-run helpers: loader-shaped fake batches (raw units, uint8 images) and an endless, resumable
fake loader, for training code that would otherwise need a dataset::

    spec = BatchSpec(("observation.images.top",), image_size=(32, 32), action_horizon=4)
    batch = spec.fake_batch(np.random.default_rng(0), batch_size=8)     # a loader batch
    loader = FakeLoader(spec, batch_size=8, seed=0)                    # for jaxact.models.train.fit
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import numpy as np

from jaxact.features import ACTION, ACTION_IS_PAD, OBS_STATE

__all__ = ["BatchSpec", "FakeLoader"]


@dataclasses.dataclass(frozen=True)
class BatchSpec:
    """Shapes of a loader batch, to make fake batches for tests and smoke runs (raw units, uint8 images)."""

    image_keys: tuple[str, ...]
    image_size: tuple[int, int] = (32, 32)
    state_dim: int = 6
    action_dim: int = 6
    action_horizon: int = 1

    def fake_batch(self, rng: np.random.Generator, batch_size: int) -> dict[str, np.ndarray]:
        """A batch whose actions depend on the state and the images (so a model can fit it)."""
        state = rng.uniform(-90, 90, (batch_size, self.state_dim)).astype(np.float32)
        batch = {OBS_STATE: state}
        brightness = np.zeros((batch_size, 1), np.float32)
        for key in self.image_keys:
            image = rng.integers(0, 256, (batch_size, *self.image_size, 3), dtype=np.uint8)
            batch[key] = image
            brightness += image.mean(axis=(1, 2, 3))[:, None] / 255.0
        steps = np.arange(self.action_horizon, dtype=np.float32)[None, :, None]
        base = np.resize(state, (batch_size, self.action_dim))[:, None, :]
        batch[ACTION] = (0.5 * base + 10.0 * brightness[:, :, None] + steps).astype(np.float32)
        batch[ACTION_IS_PAD] = np.zeros((batch_size, self.action_horizon), bool)
        batch[ACTION_IS_PAD][:, self.action_horizon // 2 + 1:] = rng.random() < 0.5
        batch["episode_index"] = rng.integers(0, 5, batch_size)
        batch["frame_index"] = rng.integers(0, 100, batch_size)
        return batch

    def norm_stats(self) -> dict[str, dict[str, np.ndarray]]:
        """Stats of the fake distribution (state ~ U(-90, 90), actions ~ 0.5 * state + ...)."""
        return {
            OBS_STATE: {"mean": np.zeros(self.state_dim, np.float32), "std": np.full(self.state_dim, 52.0, np.float32)},
            ACTION: {"mean": np.full(self.action_dim, 10.0, np.float32), "std": np.full(self.action_dim, 26.0, np.float32)},
        }


class FakeLoader:
    """An endless, resumable stream of ``BatchSpec.fake_batch`` batches (batch ``i`` depends on (seed, i) only)."""

    def __init__(self, spec: BatchSpec, batch_size: int, seed: int = 0, num_batches: int | None = None):
        self.spec, self.batch_size, self.seed, self.num_batches = spec, batch_size, seed, num_batches
        self.position = 0
        self.norm_stats = spec.norm_stats()

    def batch(self, index: int) -> dict[str, np.ndarray]:
        return self.spec.fake_batch(np.random.default_rng((self.seed, index)), self.batch_size)

    def __iter__(self):
        while self.num_batches is None or self.position < self.num_batches:
            batch = self.batch(self.position)
            self.position += 1
            yield batch
        if self.num_batches is not None:
            self.position = 0  # a finite loader restarts on the next pass (one pass per iteration)

    def state_dict(self) -> dict[str, int]:
        return {"position": self.position, "seed": self.seed}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        if int(state.get("seed", -1)) != self.seed:
            raise ValueError(f"FakeLoader.load_state_dict: saved seed {state.get('seed')!r} != {self.seed}")
        self.position = int(state["position"])
