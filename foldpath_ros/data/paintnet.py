"""
The PaintNet on-disk format: reader and writer (the torch data set over it: paintnet_dataset).

Layout (DESIGN.md section 3)::

    <root>/<category>/train_split.json     JSON list of sample folder names
    <root>/<category>/test_split.json
    <root>/<category>/<sample>/<sample>.obj        the mesh, millimetres
    <root>/<category>/<sample>/trajectory.txt      poses, millimetres and degrees

``trajectory.txt`` is ``;``-separated with one header line ``X;Y;Z;A;B;C;strokeId``; a row's
spray direction is ``Rotation.from_euler('yzx', [B, C, A], degrees=True).apply([1, 0, 0])``
and consecutive rows with the same ``strokeId`` form one path, ids ``0 .. n-1`` in order.
In memory everything is metres and unit direction vectors.

The writer picks the roll ``A = 0``: then ``direction = (cos B cos C, cos B sin C, -sin B)``,
so ``B = -asin(dz)`` and ``C = atan2(dy, dx)`` reproduce the direction exactly.
"""
from dataclasses import dataclass
import hashlib
import json
import math
import os
from pathlib import Path

from foldpath_ros.data.normalize import max_vertex_distance
import numpy as np

TRAJECTORY_FILE = 'trajectory.txt'
TRAJECTORY_HEADER = 'X;Y;Z;A;B;C;strokeId'
SCALE_CACHE_FILE = 'train_scale.json'
MM = 1000.0  # millimetres per metre


class PaintNetFormatError(ValueError):
    """A file of a PaintNet data set does not follow the format; the message names it."""


@dataclass
class PaintNetSample:
    """One sample in memory: mesh (trimesh.Trimesh, metres) and paths (K_i, 6) metres."""

    name: str
    mesh: object
    paths: list


# --------------------------------------------------------------------------------------------
# Euler angles <-> spray direction


def euler_to_direction(a, b, c):
    """
    Return unit directions (M, 3) from PaintNet angles A, B, C (M,) in degrees.

    Equals ``Rotation.from_euler('yzx', [B, C, A], degrees=True).apply([1, 0, 0])`` row by
    row (extrinsic rotations about y by B, then z by C, then x by A, applied to the x axis).
    """
    a, b, c = (np.radians(np.asarray(x, dtype=np.float64)) for x in (a, b, c))
    cb, sb, cc, sc, ca, sa = np.cos(b), np.sin(b), np.cos(c), np.sin(c), np.cos(a), np.sin(a)
    return np.stack([cb * cc, ca * cb * sc + sa * sb, sa * cb * sc - ca * sb], axis=-1)


def direction_to_euler(directions):
    """
    Return PaintNet angles (M, 3) ``[A, B, C]`` in degrees for unit ``directions`` (M, 3).

    The roll ``A`` is 0; ``B = -asin(dz)``, ``C = atan2(dy, dx)``. Directions are
    normalised first; a zero direction raises ValueError.
    """
    d = np.asarray(directions, dtype=np.float64)
    norm = np.linalg.norm(d, axis=-1, keepdims=True)
    if np.any(norm < 1e-12) or not np.all(np.isfinite(norm)):
        raise ValueError('spray directions must be finite and non-zero')
    d = d / norm
    b = -np.degrees(np.arcsin(np.clip(d[..., 2], -1.0, 1.0)))
    c = np.degrees(np.arctan2(d[..., 1], d[..., 0]))
    return np.stack([np.zeros_like(b), b, c], axis=-1)


# --------------------------------------------------------------------------------------------
# Meshes (OBJ)


def read_obj(path):
    """
    Return ``(vertices (V, 3), faces (F, 3))`` of an OBJ file, in the file's unit.

    Reads ``v`` and ``f`` records (``f`` tokens may be ``i``, ``i/t``, ``i//n``, ``i/t/n``,
    negative indices count back; polygons are fan-triangulated); other records are ignored.
    Raises :class:`PaintNetFormatError` naming the file and line on anything unreadable.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding='utf-8', errors='strict')
    except FileNotFoundError:
        raise FileNotFoundError(f'{path}: mesh file not found') from None
    except (OSError, UnicodeDecodeError) as error:
        raise PaintNetFormatError(f'{path}: unreadable mesh ({error})') from None
    vertices = []
    faces = []
    for number, line in enumerate(text.splitlines(), start=1):
        if line.startswith('v '):
            fields = line.split()
            try:
                vertices.append([float(x) for x in fields[1:4]])
            except ValueError:
                raise PaintNetFormatError(f'{path}:{number}: bad vertex {line!r}') from None
            if len(fields) < 4 or not all(math.isfinite(x) for x in vertices[-1]):
                raise PaintNetFormatError(f'{path}:{number}: bad vertex {line!r}')
        elif line.startswith('f '):
            try:
                idx = [int(tok.split('/')[0]) for tok in line.split()[1:]]
            except ValueError:
                raise PaintNetFormatError(f'{path}:{number}: bad face {line!r}') from None
            if len(idx) < 3:
                raise PaintNetFormatError(f'{path}:{number}: a face needs 3 vertices: {line!r}')
            count = len(vertices)
            idx = [i - 1 if i > 0 else count + i for i in idx]
            if any(i < 0 or i >= count for i in idx):
                raise PaintNetFormatError(
                    f'{path}:{number}: face refers to a vertex not defined before it: {line!r}')
            faces.extend([idx[0], idx[k], idx[k + 1]] for k in range(1, len(idx) - 1))
    if not vertices or not faces:
        raise PaintNetFormatError(f'{path}: unreadable mesh (no vertices or no faces)')
    return np.array(vertices, dtype=np.float64), np.array(faces, dtype=np.int64)


def read_obj_vertices(path):
    """Return only the vertices (V, 3) of an OBJ file (fast path for the scale factor)."""
    path = Path(path)
    try:
        lines = [ln for ln in path.read_text(encoding='utf-8').splitlines()
                 if ln.startswith('v ')]
    except FileNotFoundError:
        raise FileNotFoundError(f'{path}: mesh file not found') from None
    except (OSError, UnicodeDecodeError) as error:
        raise PaintNetFormatError(f'{path}: unreadable mesh ({error})') from None
    try:
        vertices = np.array([ln.split()[1:4] for ln in lines], dtype=np.float64)
    except ValueError:
        return read_obj(path)[0]  # slow path, names the bad line
    if vertices.ndim != 2 or vertices.shape[0] == 0 or vertices.shape[1] != 3:
        return read_obj(path)[0]
    return vertices


def write_obj(path, vertices, faces):
    """Write an OBJ of ``vertices`` (V, 3) (any unit, written as given) and ``faces`` (F, 3)."""
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64) + 1
    text = (('v %.4f %.4f %.4f\n' * len(vertices)) % tuple(vertices.ravel().tolist())
            + ('f %d %d %d\n' * len(faces)) % tuple(faces.ravel().tolist()))
    _write_text(path, text)


def _write_text(path, text):
    """Write ``text`` to ``path`` atomically (temporary file in the same folder + rename)."""
    path = Path(path)
    tmp = path.with_name(f'.{path.name}.{os.getpid()}.tmp')
    tmp.write_text(text, encoding='utf-8')
    os.replace(tmp, path)


# --------------------------------------------------------------------------------------------
# Trajectories


def read_trajectory(path):
    """
    Return the paths (list of (K_i, 6), metres + unit direction) of a ``trajectory.txt``.

    Raises :class:`PaintNetFormatError` naming the file and line for a missing header, a row
    without 7 columns, a non-number, NaN or infinity, a non-integer stroke id, stroke ids that
    are not ``0 .. n-1`` in order, or a file without poses.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding='utf-8')
    except FileNotFoundError:
        raise FileNotFoundError(f'{path}: trajectory file not found') from None
    except (OSError, UnicodeDecodeError) as error:
        raise PaintNetFormatError(f'{path}: unreadable trajectory ({error})') from None
    lines = text.splitlines()
    while lines and not lines[-1].strip():
        lines.pop()
    if not lines:
        raise PaintNetFormatError(f'{path}: empty trajectory file (expected a header line)')
    header = lines[0].split(';')
    if len(header) != 7:
        raise PaintNetFormatError(
            f'{path}:1: header has {len(header)} columns, expected 7 ({TRAJECTORY_HEADER})')
    if _all_numbers(header):
        raise PaintNetFormatError(
            f'{path}:1: expected the header line {TRAJECTORY_HEADER!r}, found a pose row')
    body = lines[1:]
    if not body:
        raise PaintNetFormatError(f'{path}: no poses after the header')
    counts = np.array([ln.count(';') for ln in body])
    bad = np.flatnonzero(counts != 6)
    if len(bad):
        row = body[bad[0]]
        raise PaintNetFormatError(f'{path}:{bad[0] + 2}: {row.count(";") + 1} columns, '
                                  f'expected 7 (X;Y;Z;A;B;C;strokeId): {row!r}')
    try:
        values = np.array(';'.join(body).split(';'), dtype=np.float64).reshape(-1, 7)
    except ValueError:
        for number, row in enumerate(body, start=2):
            if not _all_numbers(row.split(';')):
                raise PaintNetFormatError(f'{path}:{number}: not a number in {row!r}') from None
        raise
    finite = np.isfinite(values).all(axis=1)
    if not finite.all():
        number = int(np.flatnonzero(~finite)[0])
        raise PaintNetFormatError(
            f'{path}:{number + 2}: NaN or infinite value in {body[number]!r}')
    ids = values[:, 6]
    if np.any(ids != np.round(ids)):
        number = int(np.flatnonzero(ids != np.round(ids))[0])
        raise PaintNetFormatError(f'{path}:{number + 2}: stroke id {ids[number]} is not an '
                                  'integer')
    ids = ids.astype(np.int64)
    expected_step = np.diff(ids)
    jumps = np.flatnonzero((expected_step != 0) & (expected_step != 1))
    if ids[0] != 0 or len(jumps):
        number = 0 if ids[0] != 0 else int(jumps[0]) + 1
        previous = 'start' if number == 0 else f'stroke {ids[number - 1]}'
        raise PaintNetFormatError(
            f'{path}:{number + 2}: non-contiguous stroke ids: {ids[number]} after {previous} '
            '(ids must be 0..n-1, each stroke in consecutive rows)')
    positions = values[:, :3] / MM  # (R, 3) metres
    directions = euler_to_direction(values[:, 3], values[:, 4], values[:, 5])  # (R, 3)
    poses = np.concatenate([positions, directions], axis=1)  # (R, 6)
    starts = np.concatenate([[0], np.flatnonzero(np.diff(ids)) + 1, [len(ids)]])
    return [poses[starts[i]:starts[i + 1]] for i in range(len(starts) - 1)]


def _all_numbers(fields):
    try:
        [float(f) for f in fields]
    except ValueError:
        return False
    return True


def write_trajectory(path, paths):
    """Write ``paths`` (list of (K_i, 6), metres + direction) as a PaintNet ``trajectory.txt``."""
    rows = []
    for stroke, p in enumerate(paths):
        p = np.asarray(p, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 6 or len(p) == 0:
            raise ValueError(f'path {stroke} must have shape (K, 6) with K >= 1, got {p.shape}')
        if not np.all(np.isfinite(p)):
            raise ValueError(f'path {stroke} has NaN or infinite values')
        angles = direction_to_euler(p[:, 3:])  # (K, 3) degrees
        rows.append(np.concatenate([p[:, :3] * MM, angles, np.full((len(p), 1), stroke)], 1))
    if not rows:
        raise ValueError('a trajectory needs at least one path')
    table = np.concatenate(rows)  # (R, 7)
    fmt = '%.4f;%.4f;%.4f;%.6f;%.6f;%.6f;%d\n'
    body = (fmt * len(table)) % tuple(table.ravel().tolist())
    _write_text(path, TRAJECTORY_HEADER + '\n' + body)


# --------------------------------------------------------------------------------------------
# Samples and splits


def write_sample(sample_dir, vertices, faces, paths):
    """
    Write one sample folder: ``<name>.obj`` (vertices in metres, written in mm) + trajectory.

    ``sample_dir``'s last component is the sample name; the folder is created if needed.
    ``paths`` is a list of (K_i, 6) metres + unit direction.
    """
    sample_dir = Path(sample_dir)
    sample_dir.mkdir(parents=True, exist_ok=True)
    write_trajectory(sample_dir / TRAJECTORY_FILE, paths)
    write_obj(sample_dir / f'{sample_dir.name}.obj', np.asarray(vertices) * MM, faces)


def read_sample(sample_dir):
    """Return the :class:`PaintNetSample` in ``sample_dir`` (mesh and paths in metres)."""
    import trimesh

    sample_dir = Path(sample_dir)
    if not sample_dir.is_dir():
        raise FileNotFoundError(f'{sample_dir}: sample folder not found')
    vertices, faces = read_obj(sample_dir / f'{sample_dir.name}.obj')
    mesh = trimesh.Trimesh(vertices / MM, faces, process=False)
    return PaintNetSample(name=sample_dir.name, mesh=mesh,
                          paths=read_trajectory(sample_dir / TRAJECTORY_FILE))


def split_path(root, category, split):
    """Return the path of ``<root>/<category>/<split>_split.json``."""
    return Path(root) / category / f'{split}_split.json'


def read_split(root, category, split):
    """Return the sample names (list of str) of a category's ``split`` ('train' or 'test')."""
    path = split_path(root, category, split)
    if not path.is_file():
        raise FileNotFoundError(f'{path}: split file not found')
    try:
        names = json.loads(path.read_text(encoding='utf-8'))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise PaintNetFormatError(f'{path}: unreadable split file ({error})') from None
    if not isinstance(names, list) or not all(isinstance(n, str) and n for n in names):
        raise PaintNetFormatError(f'{path}: a split file must be a JSON list of folder names')
    return names


def write_split(root, category, split, names):
    """Write ``<root>/<category>/<split>_split.json`` listing ``names`` (atomically)."""
    path = split_path(root, category, split)
    path.parent.mkdir(parents=True, exist_ok=True)
    _write_text(path, json.dumps(list(names), indent=1) + '\n')


def _split_digest(names):
    return hashlib.sha1('\n'.join(names).encode()).hexdigest()


def category_scale_statistics(root, category, write_cache=True):
    """
    Return ``(count, sum of max vertex distances in metres)`` over a category's train split.

    Stored beside the split as ``train_scale.json`` (with the split's digest, so a changed
    split is recomputed); ``write_cache=False`` never writes.
    """
    names = read_split(root, category, 'train')
    if not names:
        raise ValueError(f'{split_path(root, category, "train")}: empty training split')
    digest = _split_digest(names)
    cache = Path(root) / category / SCALE_CACHE_FILE
    try:
        stored = json.loads(cache.read_text(encoding='utf-8'))
        if stored.get('split_sha1') == digest and stored.get('count') == len(names):
            return int(stored['count']), float(stored['sum_max_vertex_distance'])
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        pass
    total = 0.0
    for name in names:
        vertices = read_obj_vertices(Path(root) / category / name / f'{name}.obj') / MM
        total += max_vertex_distance(vertices)
    if write_cache:
        try:
            write_scale_statistics(root, category, names, total)
        except OSError:
            pass  # a read-only data set: just recompute next time
    return len(names), total


def write_scale_statistics(root, category, train_names, sum_max_vertex_distance):
    """Store a category's training-split scale statistics in ``train_scale.json``."""
    if not train_names:
        return
    _write_text(Path(root) / category / SCALE_CACHE_FILE, json.dumps({
        'count': len(train_names),
        'sum_max_vertex_distance': float(sum_max_vertex_distance),
        'mean_max_vertex_distance': float(sum_max_vertex_distance) / len(train_names),
        'split_sha1': _split_digest(train_names),
        'unit': 'metre'}, indent=1) + '\n')


def dataset_scale_factor(root, categories):
    """
    Return the normalisation factor (metres) of a data set's training split.

    The mean over all training meshes of the listed categories of the largest distance of a
    vertex from that mesh's vertex mean (PaintNet's per-dataset factor).
    """
    categories = [categories] if isinstance(categories, str) else list(categories)
    if not categories:
        raise ValueError('at least one category is required')
    count, total = 0, 0.0
    for category in categories:
        n, s = category_scale_statistics(root, category)
        count += n
        total += s
    return total / count
