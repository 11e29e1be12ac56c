"""Settings of a synthetic dataset (:class:`DatasetConfig`) and its seeded object instances.

Below :mod:`sim.make_dataset` (which writes a dataset) and :mod:`sim.reference_db` (which
writes its OS-TOG reference images), so both read the same settings and draw the same
instances without importing each other.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from sim.objects import class_id
from sim.scene import SceneConfig


@dataclasses.dataclass(frozen=True)
class DatasetConfig:
    """What :func:`sim.make_dataset.generate` draws; its JSON (:meth:`to_json`) is kept in
    ``dataset.json``, and a folder only continues with the same settings."""

    scenes: int = 100
    seed: int = 0
    views: tuple[str, ...] = ("top", "oblique")
    max_objects: int = 8
    width: int = 640
    height: int = 480
    instances: int = 16                 # seeded instances per category
    held_out_fraction: float = 0.3      # categories held out for the object-wise split
    objectwise_test_scenes: float = 0.25  # share of scenes drawn from held-out categories
    validation_fraction: float = 0.2
    max_grasps_per_object: int = 30

    def __post_init__(self):
        bad = [v for v in self.views if v not in ("top", "oblique")]
        checks = [(self.scenes >= 1, f"scenes must be >= 1, got {self.scenes}"),
                  (1 <= self.max_objects <= 255, f"max_objects must be in 1..255, got {self.max_objects}"),
                  (self.width >= 64 and self.height >= 48, f"image {self.width}x{self.height} is too small"),
                  (bool(self.views) and not bad, f"views must be top and/or oblique, got {list(self.views)}"),
                  (self.instances >= 1, f"instances must be >= 1, got {self.instances}")]
        for ok, msg in checks:
            if not ok:
                raise ValueError(f"DatasetConfig: {msg}")

    def scene_config(self) -> SceneConfig:
        return SceneConfig(width=self.width, height=self.height, max_objects=self.max_objects,
                           views=tuple(self.views))

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["views"] = list(self.views)
        return d


def instance_seed(cfg: DatasetConfig, category: str, k: int) -> int:
    """Seed of instance ``k`` of ``category`` in the pool of ``cfg`` (``cfg.instances`` per category)."""
    return int(np.random.SeedSequence([cfg.seed, class_id(category), k, 9137]).generate_state(1)[0] >> 1)
