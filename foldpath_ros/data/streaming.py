"""
Streaming procedural data set: fresh parts generated on the fly from a seed range.

Seeds: sample ``i`` of the stream is category ``categories[i % C]`` with seed
``seed_start + i // C``. The calibration set that fixes the default normalisation scale
uses seeds ``CALIBRATION_SEED_START .. CALIBRATION_SEED_START + CALIBRATION_COUNT - 1``
(1,000,000,000 .. 1,000,000,199) of every category; keep training and test seed ranges
below it (the usual layout: test seeds 0.., training seeds from 1,000,000 on, or whatever
``gen-data`` was given, as long as they do not overlap).
"""
import functools

from foldpath_ros.data import expert
from foldpath_ros.data import parts
from foldpath_ros.data.normalize import centre_of
from foldpath_ros.data.normalize import CENTRES
from foldpath_ros.data.normalize import Normalization
from foldpath_ros.data.normalize import scale_factor
from foldpath_ros.data.surface import sample_surface
import numpy as np
import torch
from torch.utils.data import get_worker_info
from torch.utils.data import IterableDataset

CALIBRATION_SEED_START = 1_000_000_000
CALIBRATION_COUNT = 200


@functools.lru_cache(maxsize=None)
def _category_distances(category):
    distances = []
    for seed in range(CALIBRATION_SEED_START, CALIBRATION_SEED_START + CALIBRATION_COUNT):
        vertices = parts.make_part(category, seed).mesh.vertices
        distances.append(scale_factor([vertices]))
    return tuple(distances)


def procedural_scale_factor(categories):
    """
    Return the normalisation scale (metres) of procedural data of ``categories``.

    PaintNet's factor (mean over meshes of the largest vertex distance from the vertex mean)
    over the fixed calibration set: ``CALIBRATION_COUNT`` parts per category. Deterministic.
    """
    categories = _check_categories(categories)
    distances = [d for c in categories for d in _category_distances(c)]
    return float(np.mean(distances))


def _check_categories(categories):
    if isinstance(categories, str):
        categories = (categories,)
    categories = tuple(categories)
    if not categories:
        raise ValueError('at least one category is required')
    for c in categories:
        if c not in parts.CATEGORIES:
            raise ValueError(f'unknown category {c!r}; expected one of {parts.CATEGORIES}')
    return categories


def make_item(category, seed, num_points, scale, centre='vertices'):
    """
    Return the data-set item (the dict of the data contract) of one procedural part.

    The surface sample uses ``numpy.random.default_rng([category index, seed, 1])``, so the
    item is a deterministic function of its arguments. ``centre``: 'vertices' (the mesh
    vertex mean, the data contract) or 'surface' (the area-weighted surface centroid).
    """
    part = parts.make_part(category, seed)
    mesh = part.mesh
    norm = Normalization(centre_of(mesh.vertices, mesh.faces, centre), scale)
    rng = np.random.default_rng([parts.CATEGORIES.index(category), int(seed), 1])
    points = sample_surface(mesh.vertices, mesh.faces, num_points, rng)  # (P, 3) metres
    paths = [norm.to_model(p).astype(np.float32) for p in expert.expert_paths(part)]
    return {
        'points': norm.to_model(points).astype(np.float32),
        'paths': paths,
        'category': category,
        'name': part.name,
        'centre': norm.centre,
        'scale': norm.scale,
    }


class StreamingParts(IterableDataset):
    """
    Torch ``IterableDataset`` of fresh procedural parts, split over workers and DDP ranks.

    ``categories``: a category name or a sequence of them (interleaved). ``seed_start``: the
    first seed. ``num_points``: points P sampled on each surface. ``scale``: normalisation
    factor in metres, default :func:`procedural_scale_factor` of the categories.
    ``length``: number of items per pass over the data set (all ranks and workers together);
    ``None`` streams for ever. Stream index ``i`` goes to shard ``i % S`` with
    ``S = world_size * num_workers`` and shard ``rank * num_workers + worker_id``, so every
    item is produced exactly once per pass. ``centre``: see :func:`make_item`.
    """

    def __init__(self, categories, seed_start=0, num_points=5120, scale=None, length=None,
                 centre='vertices'):
        """Validate the arguments and fix the scale (computed once, here, if ``None``)."""
        super().__init__()
        self.categories = _check_categories(categories)
        self.seed_start = int(seed_start)
        if self.seed_start < 0:
            raise ValueError(f'seed_start must be >= 0, got {seed_start}')
        self.num_points = int(num_points)
        if self.num_points < 1:
            raise ValueError(f'num_points must be >= 1, got {num_points}')
        if length is not None and int(length) < 0:
            raise ValueError(f'length must be >= 0 or None, got {length}')
        self.length = None if length is None else int(length)
        # An endless stream is checked at its start only: from below the calibration seeds
        # it would take ~1e9 parts per category to reach them.
        last_seed = (self.seed_start if self.length is None
                     else self.seed_start + (self.length - 1) // len(self.categories))
        overlaps = (self.seed_start < CALIBRATION_SEED_START + CALIBRATION_COUNT
                    and last_seed >= CALIBRATION_SEED_START)
        if overlaps and (self.length is None or self.length > 0):
            raise ValueError(
                f'seed range from {self.seed_start} overlaps the calibration seeds '
                f'{CALIBRATION_SEED_START}..{CALIBRATION_SEED_START + CALIBRATION_COUNT - 1}')
        if centre not in CENTRES:
            raise ValueError(f'centre must be one of {CENTRES}, got {centre!r}')
        self.centre = centre
        self.scale = float(procedural_scale_factor(self.categories) if scale is None else scale)
        if not np.isfinite(self.scale) or self.scale <= 0:
            raise ValueError(f'scale must be a positive number of metres, got {scale}')

    def __len__(self):
        """Return the items per pass (all shards together); an endless stream has none."""
        if self.length is None:
            raise TypeError('an endless StreamingParts (length=None) has no len()')
        return self.length

    def item(self, index):
        """Return item ``index`` of the stream (the same whichever shard produces it)."""
        c = len(self.categories)
        return make_item(self.categories[index % c], self.seed_start + index // c,
                         self.num_points, self.scale, self.centre)

    def _shard(self):
        info = get_worker_info()
        workers, worker = (1, 0) if info is None else (info.num_workers, info.id)
        ranks, rank = 1, 0
        if torch.distributed.is_available() and torch.distributed.is_initialized():
            ranks, rank = torch.distributed.get_world_size(), torch.distributed.get_rank()
        return rank * workers + worker, ranks * workers

    def __iter__(self):
        """Yield this shard's items in stream order."""
        shard, shards = self._shard()
        index = shard
        while self.length is None or index < self.length:
            yield self.item(index)
            index += shards
