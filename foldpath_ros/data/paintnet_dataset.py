"""
A map-style torch data set over a PaintNet-format folder, and the collate of its items.

The format itself (files, splits, the data set's scale factor) is :mod:`.paintnet`; this module
turns its samples into the item dicts training and evaluation use: a cloud sampled on the
mesh surface and the paths, both in the network's normalised space.
"""
import math
from pathlib import Path

from foldpath_ros.data.normalize import centre_of
from foldpath_ros.data.normalize import CENTRES
from foldpath_ros.data.normalize import Normalization
from foldpath_ros.data.surface import sample_surface
import numpy as np

from .paintnet import dataset_scale_factor, read_sample, read_split, split_path


class PaintNetDataset:
    """
    Map-style torch data set over a PaintNet-format folder; items are the contract dicts.

    (A plain class with ``__len__``/``__getitem__``, which is all ``DataLoader`` needs, so
    reading the format does not import torch; :func:`collate_samples` does.)

    ``root``: the data set folder; ``categories``: a name or a list (samples are listed
    category by category, in split order); ``split``: 'train' or 'test'; ``num_points``:
    points P sampled on each mesh surface (uniform by area). ``resample_each_epoch``: draw a
    new cloud every epoch (call :meth:`set_epoch`), else one fixed cloud per sample.
    ``cache``: keep parsed meshes, paths (and fixed clouds) in memory. ``scale``: the
    normalisation factor in metres, default :func:`dataset_scale_factor` of the training
    split (also for the test split). ``centre``: 'vertices' (the mesh vertex mean, PaintNet's
    convention) or 'surface' (area-weighted surface centroid). Clouds are seeded by
    (sample index, epoch): reproducible.
    """

    def __init__(self, root, categories, split='train', num_points=5120,
                 resample_each_epoch=False, cache=True, scale=None, centre='vertices'):
        """List the samples, check that their folders exist, and fix the scale."""
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f'{self.root}: data set folder not found')
        self.categories = [categories] if isinstance(categories, str) else list(categories)
        if not self.categories:
            raise ValueError('at least one category is required')
        if split not in ('train', 'test'):
            raise ValueError(f"split must be 'train' or 'test', got {split!r}")
        self.split = split
        self.num_points = int(num_points)
        if self.num_points < 1:
            raise ValueError(f'num_points must be >= 1, got {num_points}')
        if centre not in CENTRES:
            raise ValueError(f'centre must be one of {CENTRES}, got {centre!r}')
        self.centre = centre
        self.resample_each_epoch = bool(resample_each_epoch)
        self.cache = bool(cache)
        self.epoch = 0
        self.samples = []  # (category, name)
        for category in self.categories:
            folder = self.root / category
            if not folder.is_dir():
                raise FileNotFoundError(f'{folder}: category folder not found')
            names = read_split(self.root, category, split)
            for name in names:
                if not (folder / name).is_dir():
                    raise FileNotFoundError(f'{split_path(self.root, category, split)}: lists '
                                            f'{name!r}, but {folder / name} does not exist')
            self.samples.extend((category, name) for name in names)
        if not self.samples:
            raise ValueError(f'{self.root}: no {split} samples in categories {self.categories}')
        self.scale = float(dataset_scale_factor(self.root, self.categories)
                           if scale is None else scale)
        if not math.isfinite(self.scale) or self.scale <= 0:
            raise ValueError(f'scale must be a positive number of metres, got {scale}')
        self._samples = {}
        self._clouds = {}

    def __len__(self):
        """Return the number of samples."""
        return len(self.samples)

    def set_epoch(self, epoch):
        """Set the epoch that seeds re-drawn clouds (with ``resample_each_epoch``)."""
        self.epoch = int(epoch)

    def sample(self, index):
        """Return the :class:`PaintNetSample` of item ``index`` (metres), cached if enabled."""
        if index in self._samples:
            return self._samples[index]
        category, name = self.samples[index]
        sample = read_sample(self.root / category / name)
        if self.cache:
            self._samples[index] = sample
        return sample

    def _normalization(self, sample):
        return Normalization(centre_of(sample.mesh.vertices, sample.mesh.faces, self.centre),
                             self.scale)

    def _index(self, index):
        if not -len(self) <= index < len(self):
            raise IndexError(f'index {index} out of range for {len(self)} samples')
        return index % len(self)

    def clouds(self, index, draws):
        """
        Return the normalised points, float32 (P, 3) each, of sample ``index``'s ``draws``.

        Draw ``d`` is the cloud ``__getitem__`` gives in epoch ``d`` with
        ``resample_each_epoch`` (draw 0: the fixed cloud); a test-time ensemble's samplings.
        """
        index = self._index(index)
        sample = self.sample(index)
        norm = self._normalization(sample)
        return [self._draw(index, sample, norm, draw) for draw in draws]

    def _draw(self, index, sample, norm, draw):
        rng = np.random.default_rng([index, int(draw), 2])
        return norm.to_model(sample_surface(sample.mesh.vertices, sample.mesh.faces,
                                            self.num_points, rng)).astype(np.float32)

    def __getitem__(self, index):
        """Return the item dict of sample ``index`` (normalised cloud and paths)."""
        index = self._index(index)
        category, name = self.samples[index]
        sample = self.sample(index)
        norm = self._normalization(sample)
        epoch = self.epoch if self.resample_each_epoch else 0
        points = self._clouds.get(index) if not self.resample_each_epoch else None
        if points is None:
            points = self._draw(index, sample, norm, epoch)
            if self.cache and not self.resample_each_epoch:
                self._clouds[index] = points
        return {
            'points': points,
            'paths': [norm.to_model(p).astype(np.float32) for p in sample.paths],
            'category': category,
            'name': name,
            'centre': norm.centre,
            'scale': norm.scale,
        }


def network_batches(dataset, indices, batch_size, canonical):
    """
    Yield ``(items, batch)`` for ``dataset[indices]`` in batches of ``batch_size``.

    ``canonical``: each item is first turned into its canonical yaw
    (:func:`foldpath_ros.data.canonical.to_canonical`, which records the ``rotation``), as a
    model trained in it needs; ``batch`` is :func:`collate_samples` of the items.
    """
    from foldpath_ros.data.canonical import to_canonical

    for start in range(0, len(indices), batch_size):
        items = [dataset[i] for i in indices[start:start + batch_size]]
        if canonical:
            items = [to_canonical(item) for item in items]
        yield items, collate_samples(items)


def collate_samples(items):
    """
    Collate data-set items into a batch dict.

    ``'points'``: torch.float32 [B, P, 3]; ``'paths'``: list (len B) of lists of
    torch.float32 (K_i, 6); ``'category'``, ``'name'``, ``'centre'`` (np (3,)), ``'scale'``:
    lists of length B.
    """
    import torch

    if not items:
        raise ValueError('cannot collate an empty batch')
    counts = {it['points'].shape for it in items}
    if len(counts) != 1:
        raise ValueError(f'all clouds in a batch need the same shape, got {sorted(counts)}')
    return {
        'points': torch.from_numpy(np.stack([it['points'] for it in items])).float(),
        'paths': [[torch.from_numpy(np.asarray(p, dtype=np.float32)) for p in it['paths']]
                  for it in items],
        'category': [it['category'] for it in items],
        'name': [it['name'] for it in items],
        'centre': [it['centre'] for it in items],
        'scale': [it['scale'] for it in items],
    }
