"""
Reading a part for planning offline: a mesh (sampled on its surface) or a point cloud file.

Used by ``foldpath plan`` and the demo cell. Meshes through trimesh (``.obj .stl .ply .off
.glb .gltf``), clouds as ``.npy`` ``(M, 3)``, ``.xyz`` text or a ``.ply`` without faces.
"""
from pathlib import Path

MESH_SUFFIXES = ('.obj', '.stl', '.ply', '.off', '.glb', '.gltf')
CLOUD_SUFFIXES = ('.npy', '.xyz', '.ply')
#: Metres per unit of the input.
UNIT_SCALE = {'m': 1.0, 'mm': 1e-3}


def load_part_points(path, units='m', surface_points=20000, seed=0):
    """
    Return ``(points (M, 3) metres, mesh or None)`` read from a mesh or cloud file.

    Meshes are sampled uniformly on their surface (``surface_points``, seeded). Raises
    FileNotFoundError / ValueError naming the file.
    """
    import numpy as np

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f'input not found: {path}')
    scale = UNIT_SCALE[units]
    suffix = path.suffix.lower()
    if suffix == '.npy':
        try:
            points = np.load(path, allow_pickle=False)
        except (ValueError, OSError) as error:
            raise ValueError(f'{path}: not a readable .npy array: {error}') from None
        numeric = np.issubdtype(points.dtype, np.number)
        if points.ndim != 2 or points.shape[1] != 3 or not numeric:
            raise ValueError(f'{path}: expected a numeric (M, 3) array, got {points.dtype} '
                             f'{points.shape}')
        return points.astype(np.float64) * scale, None
    if suffix == '.xyz':
        try:
            points = np.loadtxt(path, dtype=np.float64, ndmin=2)
        except ValueError as error:
            raise ValueError(f'{path}: not an x y z text file: {error}') from None
        if points.shape[1] < 3:
            raise ValueError(f'{path}: expected at least 3 columns, got {points.shape[1]}')
        return points[:, :3] * scale, None
    if suffix not in MESH_SUFFIXES:
        raise ValueError(f'{path}: unsupported input type {suffix!r}; use one of '
                         f'{sorted(set(MESH_SUFFIXES + CLOUD_SUFFIXES))}')
    import trimesh

    from foldpath_ros.data.surface import sample_surface

    try:
        loaded = trimesh.load(str(path), process=False)
    except Exception as error:  # noqa: B902 - trimesh raises many types for bad files
        raise ValueError(f'{path}: cannot read: {error}') from None
    if isinstance(loaded, trimesh.Scene):
        loaded = loaded.to_geometry() if hasattr(loaded, 'to_geometry') else loaded.dump(
            concatenate=True)
    if isinstance(loaded, trimesh.PointCloud):
        return np.asarray(loaded.vertices, dtype=np.float64) * scale, None
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise ValueError(f'{path}: no triangles and no points in the file')
    loaded.apply_scale(scale)
    try:
        points = sample_surface(loaded.vertices, loaded.faces, int(surface_points),
                                np.random.default_rng(seed))
    except ValueError as error:
        raise ValueError(f'{path}: {error}') from None
    return points, loaded
