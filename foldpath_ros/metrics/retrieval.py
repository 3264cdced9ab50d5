"""
Retrieval baseline: the nearest training part donates its expert paths.

For a test part, every training part of the same category is compared by the symmetric chamfer
distance (mean of squared nearest-neighbour distances both ways) between point clouds sampled
on the two meshes, each centred on its mesh-vertex mean and divided by the category's dataset
scale factor (the network's input normalisation). The nearest one donates its GT paths, mapped
onto the test part by the per-axis affine map that takes the donor's axis-aligned bounding
box onto the test part's (positions ``c_t + (p - c_d) * e_t / e_d`` with ``c`` box centres
and ``e`` box extents; directions by the inverse-transpose of that map, renormalised, which
keeps a direction normal to a face normal to the stretched face). Each donated path gets the
confidence ``exp(-rms / 0.1)``, ``rms = sqrt(chamfer / 2)`` the root-mean-square
nearest-neighbour distance between the clouds (normalised units): 1 for a perfect match,
lower the farther the donor, so the AP ranking puts well-matched parts first.

It is what a simple method gets without learning: a lower bound every learned planner must
beat, scored through exactly the same ``foldpath score`` path.
"""
import numpy as np
from scipy.spatial import cKDTree

RETRIEVAL_POINTS = 1024
"""Points sampled per mesh for the chamfer comparison."""
CONFIDENCE_RMS = 0.1
"""RMS cloud distance (normalised units) at which the donated confidence falls to 1/e."""


def cloud_chamfer(a, b):
    """Return the symmetric chamfer (mean squared NN distance both ways) of (n, 3), (m, 3)."""
    a_to_b, _ = cKDTree(b).query(a, k=1)
    b_to_a, _ = cKDTree(a).query(b, k=1)
    return float(np.mean(a_to_b ** 2) + np.mean(b_to_a ** 2))


def normalised_cloud(mesh, scale, count=RETRIEVAL_POINTS, seed=0):
    """Return ``count`` points (count, 3) on ``mesh``, centred on its vertex mean, / ``scale``."""
    from foldpath_ros.data.surface import sample_surface
    rng = np.random.default_rng(seed)
    points = sample_surface(mesh.vertices, mesh.faces, count, rng)
    return (points - np.asarray(mesh.vertices).mean(axis=0)) / scale


def transfer_paths(paths, donor_mesh, target_mesh):
    """
    Map paths (list of (K, 6) metres) from the donor part onto the target part's bounding box.

    Returns
    -------
    list of (K, 6) arrays in the target's frame (metres, unit directions).

    """
    donor_low, donor_high = donor_mesh.bounds
    target_low, target_high = target_mesh.bounds
    donor_extent = np.maximum(donor_high - donor_low, 1e-9)
    target_extent = np.maximum(target_high - target_low, 1e-9)
    stretch = target_extent / donor_extent  # (3,)
    donor_centre = (donor_low + donor_high) / 2
    target_centre = (target_low + target_high) / 2
    out = []
    for path in paths:
        path = np.asarray(path, dtype=np.float64)
        positions = target_centre + (path[:, :3] - donor_centre) * stretch  # (K, 3)
        directions = path[:, 3:] / stretch  # inverse-transpose of a diagonal map
        directions /= np.linalg.norm(directions, axis=1, keepdims=True)
        out.append(np.concatenate([positions, directions], axis=1))  # (K, 6)
    return out


def retrieval_predictions(data_root, category, split='test', max_samples=None, progress=None):
    """
    Yield ``(name, paths (list of (K, 6) metres), confidences (N,))`` for a category's split.

    Parameters
    ----------
    data_root
        a PaintNet-format data set.
    category
        the category folder name.
    split
        the split to predict for (donors always come from 'train').
    max_samples
        predict for at most this many samples.
    progress
        optional ``tqdm``-like wrapper.

    """
    from pathlib import Path

    from foldpath_ros.data import paintnet
    root = Path(data_root)
    scale = paintnet.dataset_scale_factor(root, [category])
    donors = paintnet.read_split(root, category, 'train')
    if not donors:
        raise ValueError(f'{root}/{category}: the train split is empty; nothing to retrieve')
    donor_samples = [paintnet.read_sample(root / category / name) for name in donors]
    donor_clouds = [normalised_cloud(s.mesh, scale, seed=1) for s in donor_samples]
    names = paintnet.read_split(root, category, split)
    if max_samples is not None:
        names = names[:max_samples]
    wrap = progress or (lambda iterable, **_: iterable)
    for name in wrap(names, desc=f'{category}: retrieval', unit='sample'):
        target = paintnet.read_sample(root / category / name)
        cloud = normalised_cloud(target.mesh, scale, seed=2)
        distances = [cloud_chamfer(cloud, donor) if donor_name != name else np.inf
                     for donor, donor_name in zip(donor_clouds, donors)]
        best = int(np.argmin(distances))
        donor = donor_samples[best]
        paths = transfer_paths(donor.paths, donor.mesh, target.mesh)
        confidence = float(np.exp(-np.sqrt(distances[best] / 2) / CONFIDENCE_RMS))
        yield name, paths, np.full(len(paths), confidence)
