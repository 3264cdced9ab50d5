"""
Writing a procedural data set in the PaintNet format, resumable and in parallel.

Seeds ``seed .. seed + num - 1`` of every requested category become sample folders
``<out>/<category>/<category>_<seed:07d>``. Each folder is written into a temporary sibling
and renamed into place, so a folder that exists is complete; a re-run skips it. The split is
a fixed function of a sample's index ``i`` in the range: it is a test sample when
``floor((i + 1) f) > floor(i f)`` for the test fraction ``f`` (test samples spread evenly over
the range, and a longer run keeps the split of the shorter one).
"""
import math
import os
from pathlib import Path
import shutil

from foldpath_ros.data import expert
from foldpath_ros.data import paintnet
from foldpath_ros.data import parts
from foldpath_ros.data.normalize import max_vertex_distance
import numpy as np

TMP_PREFIX = '.tmp-'


def is_test_index(index, test_fraction):
    """Return True when sample ``index`` of a generated range belongs to the test split."""
    return math.floor((index + 1) * test_fraction) > math.floor(index * test_fraction)


def sample_dir(out, category, seed):
    """Return the folder of the procedural sample ``(category, seed)`` under ``out``."""
    return Path(out) / category / parts.sample_name(category, seed)


def generate_sample(out, category, seed):
    """
    Write sample ``(category, seed)`` under ``out`` unless it exists; return its scale term.

    The return value is the largest distance of a mesh vertex from the vertex mean (metres),
    the sample's term in the data set's normalisation factor.
    """
    final = sample_dir(out, category, seed)
    mesh_file = final / f'{final.name}.obj'
    if final.is_dir():
        if mesh_file.is_file() and (final / paintnet.TRAJECTORY_FILE).is_file():
            return max_vertex_distance(paintnet.read_obj_vertices(mesh_file) / paintnet.MM)
        shutil.rmtree(final)  # a file was removed by hand: write the sample again
    part = parts.make_part(category, seed)
    paths = expert.expert_paths(part)
    tmp = final.with_name(f'{TMP_PREFIX}{final.name}-{os.getpid()}')
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    # Files carry the final name; the folder is renamed into place once both are written.
    paintnet.write_trajectory(tmp / paintnet.TRAJECTORY_FILE, paths)
    paintnet.write_obj(tmp / f'{final.name}.obj', part.mesh.vertices * paintnet.MM,
                       part.mesh.faces)
    try:
        os.rename(tmp, final)
    except OSError:
        if not final.is_dir():
            raise
        shutil.rmtree(tmp)  # another process finished it first
    return max_vertex_distance(part.mesh.vertices)


def _work(job):
    out, category, seed = job
    return category, seed, generate_sample(out, category, seed)


def generate_dataset(out, categories, num, seed=0, workers=1, test_fraction=0.1,
                     progress=True):
    """
    Generate (or complete) a procedural PaintNet-format data set; return per-category counts.

    Writes the samples, then ``train_split.json``/``test_split.json`` and the training
    split's scale statistics (``train_scale.json``) for every category. ``workers`` > 1 uses
    a process pool. Returns ``{category: (train count, test count)}``.
    """
    categories = [categories] if isinstance(categories, str) else list(categories)
    for c in categories:
        if c not in parts.CATEGORIES:
            raise ValueError(f'unknown category {c!r}; expected one of {parts.CATEGORIES}')
    num, seed, workers = int(num), int(seed), int(workers)
    if num < 1:
        raise ValueError(f'--num must be >= 1, got {num}')
    if seed < 0:
        raise ValueError(f'--seed must be >= 0, got {seed}')
    if workers < 1:
        raise ValueError(f'--workers must be >= 1, got {workers}')
    if not 0.0 <= test_fraction < 1.0:
        raise ValueError(f'--test-fraction must be in [0, 1), got {test_fraction}')
    out = Path(out)
    for c in categories:
        (out / c).mkdir(parents=True, exist_ok=True)
        for stale in (out / c).glob(f'{TMP_PREFIX}*'):
            shutil.rmtree(stale, ignore_errors=True)  # left by an interrupted run
    jobs = [(str(out), c, s) for c in categories for s in range(seed, seed + num)]
    distances = {}
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=len(jobs), unit='sample', desc='gen-data')
    try:
        if workers == 1:
            results = map(_work, jobs)
            for category, s, distance in results:
                distances[category, s] = distance
                if bar is not None:
                    bar.update(1)
        else:
            import multiprocessing

            method = 'fork' if 'fork' in multiprocessing.get_all_start_methods() else 'spawn'
            with multiprocessing.get_context(method).Pool(workers) as pool:
                for category, s, distance in pool.imap_unordered(_work, jobs, chunksize=8):
                    distances[category, s] = distance
                    if bar is not None:
                        bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    counts = {}
    for c in categories:
        train, test, train_distances = [], [], []
        for i, s in enumerate(range(seed, seed + num)):
            name = parts.sample_name(c, s)
            if is_test_index(i, test_fraction):
                test.append(name)
            else:
                train.append(name)
                train_distances.append(distances[c, s])
        paintnet.write_split(out, c, 'train', train)
        paintnet.write_split(out, c, 'test', test)
        paintnet.write_scale_statistics(out, c, train, float(np.sum(train_distances)))
        counts[c] = (len(train), len(test))
    return counts
