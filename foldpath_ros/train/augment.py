"""
Training augmentations that keep expert spray paths valid.

Each operates on a dataset item dict (``'points'`` ``(P, 3)`` and ``'paths'`` list of
``(K_i, 6)``, normalised space, z up) and returns a new dict; nothing is modified in place:

- rotation about the vertical axis by an angle uniform in ``[0, 2π)``: gravity stays down, so
  a paint-shop programmer's paths on the rotated part are the rotated paths;
- mirroring in x or y (each with probability ``mirror_probability``): positions and spray
  directions are mirrored alike, path order and waypoint order are unchanged; a mirrored part
  is a valid part and the mirrored passes still cover it at the same spacing;
- isotropic scale jitter by a factor uniform in ``scale_range`` (default ±5 %). Positions scale,
  directions do not. The expert's pass spacing comes from the spray width, a fixed length, so a
  scaled part's true expert paths would keep the spacing and change the pass count; the range is
  kept small enough that the spacing error (±5 % of ~0.1 m) stays well inside the spray
  overlap and never implies a different pass count. Dataset normalisation is by one
  per-dataset factor, so this is a physical size change (within the categories' size range).

The random draws come from a caller-supplied ``numpy.random.Generator`` so a training step's
augmentation is a pure function of ``(seed, step, index)``: exact resume needs no RNG state.
"""
from dataclasses import dataclass
import math

from foldpath_ros.data.canonical import rotation_z
import numpy as np


@dataclass(frozen=True)
class AugmentConfig:
    """Which augmentations run and their ranges."""

    rotate_z: bool = True
    mirror_probability: float = 0.5
    scale_range: tuple = (0.95, 1.05)

    def __post_init__(self):
        """Validate the ranges."""
        if not 0.0 <= self.mirror_probability <= 1.0:
            raise ValueError(f'augment.mirror_probability must be in [0, 1], got '
                             f'{self.mirror_probability}')
        low, high = (float(v) for v in self.scale_range)
        if not (0.5 <= low <= high <= 2.0):
            raise ValueError(f'augment.scale_range must satisfy 0.5 <= low <= high <= 2, got '
                             f'{self.scale_range}')
        object.__setattr__(self, 'scale_range', (low, high))

    @property
    def enabled(self):
        """Return True when any augmentation can change an item."""
        return self.rotate_z or self.mirror_probability > 0.0 or \
            self.scale_range != (1.0, 1.0)


def _apply_linear(item, matrix):
    """
    Return a copy of ``item`` with positions and directions mapped by ``matrix``.

    ``matrix`` is ``(3, 3)``; positions get ``matrix`` (including any scale), directions its
    rotation/reflection part renormalised to unit length.
    """
    out = dict(item)
    points = np.asarray(item['points'])
    out['points'] = (points @ matrix.T).astype(points.dtype)  # (P, 3)
    paths = []
    for path in item['paths']:
        path = np.asarray(path)
        positions = path[:, :3] @ matrix.T  # (K, 3)
        directions = path[:, 3:] @ matrix.T
        directions /= np.maximum(np.linalg.norm(directions, axis=-1, keepdims=True), 1e-12)
        paths.append(np.concatenate([positions, directions], axis=-1).astype(path.dtype))
    out['paths'] = paths
    return out


def rotate_z(item, angle):
    """Return ``item`` rotated about the vertical axis by ``angle`` radians."""
    return _apply_linear(item, rotation_z(angle))


def mirror(item, axis):
    """Return ``item`` mirrored in ``axis`` (0 = x, 1 = y); path order unchanged."""
    if axis not in (0, 1):
        raise ValueError(f'mirror: axis must be 0 (x) or 1 (y), got {axis}')
    matrix = np.eye(3)
    matrix[axis, axis] = -1.0
    return _apply_linear(item, matrix)


def scale(item, factor):
    """Return ``item`` with positions scaled by ``factor`` about the origin (directions kept)."""
    if not factor > 0.0:
        raise ValueError(f'scale: factor must be > 0, got {factor}')
    return _apply_linear(item, np.eye(3) * factor)


def augment_item(item, config, rng):
    """Return ``item`` with the augmentations of ``config`` drawn from ``rng`` (one matrix)."""
    matrix = np.eye(3)
    if config.rotate_z:
        matrix = rotation_z(rng.uniform(0.0, 2.0 * math.pi)) @ matrix
    for axis in (0, 1):
        if rng.random() < config.mirror_probability:
            reflection = np.eye(3)
            reflection[axis, axis] = -1.0
            matrix = reflection @ matrix
    factor = rng.uniform(*config.scale_range)
    if np.allclose(matrix, np.eye(3)) and factor == 1.0:
        return item
    # Directions use the orthogonal part only; _apply_linear renormalises, so the isotropic
    # scale factor cancels for them.
    return _apply_linear(item, matrix * factor)
