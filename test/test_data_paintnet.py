"""Tests of the PaintNet format: Euler conversion vs scipy, round trips, bad files, Dataset."""
import json

from foldpath_ros.data import expert
from foldpath_ros.data import paintnet
from foldpath_ros.data import parts
from foldpath_ros.data.paintnet_dataset import collate_samples, PaintNetDataset
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

HEADER = paintnet.TRAJECTORY_HEADER


def test_euler_to_direction_matches_scipy():
    angles = np.random.default_rng(0).uniform(-180, 180, size=(500, 3))  # A, B, C
    expected = Rotation.from_euler('yzx', angles[:, [1, 2, 0]], degrees=True).apply([1, 0, 0])
    got = paintnet.euler_to_direction(angles[:, 0], angles[:, 1], angles[:, 2])
    np.testing.assert_allclose(got, expected, atol=1e-12)


def test_writer_angles_reproduce_the_direction_through_scipy():
    rng = np.random.default_rng(1)
    d = rng.normal(size=(500, 3))
    d = np.concatenate([d, [[0, 0, 1], [0, 0, -1], [1, 0, 0], [-1, 0, 0], [0, -1, 0]]])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    a, b, c = paintnet.direction_to_euler(d).T
    np.testing.assert_array_equal(a, 0.0)
    back = Rotation.from_euler('yzx', np.stack([b, c, a], 1), degrees=True).apply([1, 0, 0])
    np.testing.assert_allclose(back, d, atol=1e-12)


def test_sample_round_trip(tmp_path):
    part = parts.make_part('containers', 4)
    paths = expert.expert_paths(part)
    folder = tmp_path / 'containers' / part.name
    paintnet.write_sample(folder, part.mesh.vertices, part.mesh.faces, paths)
    assert (folder / f'{part.name}.obj').is_file() and (folder / 'trajectory.txt').is_file()
    header = (folder / 'trajectory.txt').read_text().splitlines()[0]
    assert header == 'X;Y;Z;A;B;C;strokeId'
    sample = paintnet.read_sample(folder)
    assert sample.name == part.name and len(sample.paths) == len(paths)
    for got, want in zip(sample.paths, paths):
        assert got.shape == want.shape
        np.testing.assert_allclose(got[:, :3], want[:, :3], atol=1e-7)  # 0.1 um on disk
        np.testing.assert_allclose(got[:, 3:], want[:, 3:], atol=1e-6)
    np.testing.assert_allclose(sample.mesh.vertices, part.mesh.vertices, atol=1e-7)
    np.testing.assert_array_equal(sample.mesh.faces, part.mesh.faces)
    # Millimetres on disk.
    first_vertex = next(ln for ln in (folder / f'{part.name}.obj').read_text().splitlines()
                        if ln.startswith('v '))
    np.testing.assert_allclose([float(x) for x in first_vertex.split()[1:]],
                               part.mesh.vertices[0] * 1000.0, atol=1e-4)


def _trajectory(tmp_path, rows, header=HEADER):
    path = tmp_path / 'trajectory.txt'
    path.write_text('\n'.join([header] + rows) + '\n')
    return path


def test_reader_splits_strokes_and_converts_units(tmp_path):
    path = _trajectory(tmp_path, ['1000;0;0;0;0;0;0', '2000;0;0;0;90;0;0',
                                  '0;500;0;0;0;90;1'])
    paths = paintnet.read_trajectory(path)
    assert [len(p) for p in paths] == [2, 1]
    np.testing.assert_allclose(paths[0], [[1, 0, 0, 1, 0, 0], [2, 0, 0, 0, 0, -1]], atol=1e-12)
    np.testing.assert_allclose(paths[1], [[0, 0.5, 0, 0, 1, 0]], atol=1e-12)


@pytest.mark.parametrize('rows,message', [
    (['0;0;0;0;0;0;0', '0;0;0;0;0;0;2'], r'trajectory.txt:3: non-contiguous stroke ids'),
    (['0;0;0;0;0;0;0', '0;0;0;0;0;0;1', '0;0;0;0;0;0;0'], r':4: non-contiguous'),
    (['0;0;0;0;0;0;1'], r':2: non-contiguous'),
    (['0;0;0;0;0;0;0', '0;nan;0;0;0;0;0'], r':3: NaN'),
    (['0;0;0;0;0;0;0', '0;0;0;0;0;0'], r':3: 6 columns, expected 7'),
    (['0;0;0;0;0;0;0;4'], r':2: 8 columns'),
    (['0;0;zero;0;0;0;0'], r':2: not a number'),
    (['0;0;0;0;0;0;0.5'], r':2: stroke id 0.5 is not an integer'),
    ([], r'no poses'),
])
def test_bad_trajectories_name_file_and_line(tmp_path, rows, message):
    path = _trajectory(tmp_path, rows)
    with pytest.raises(paintnet.PaintNetFormatError, match=message) as info:
        paintnet.read_trajectory(path)
    assert str(path) in str(info.value)


def test_trajectory_without_header_is_rejected(tmp_path):
    path = _trajectory(tmp_path, ['0;0;0;0;0;0;0'], header='1;2;3;0;0;0;0')
    with pytest.raises(paintnet.PaintNetFormatError, match=':1: expected the header'):
        paintnet.read_trajectory(path)


@pytest.mark.parametrize('text,message', [
    ('v 0 0 0\nv 1 0 0\nv x 1 0\nf 1 2 3\n', r'mesh.obj:3: bad vertex'),
    ('v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 4\n', r'mesh.obj:4: face refers to a vertex'),
    ('v 0 0 0\nv 1 0 0\nf 1 2\n', r'mesh.obj:3: a face needs 3'),
    ('# nothing here\n', r'unreadable mesh'),
    ('v 0 0 0\nv 1 0 0\nv 0 1 nan\nf 1 2 3\n', r'mesh.obj:3: bad vertex'),
])
def test_bad_meshes_name_file_and_line(tmp_path, text, message):
    path = tmp_path / 'mesh.obj'
    path.write_text(text)
    with pytest.raises(paintnet.PaintNetFormatError, match=message):
        paintnet.read_obj(path)


def test_obj_reader_handles_polygons_slashes_and_negative_indices(tmp_path):
    path = tmp_path / 'quad.obj'
    path.write_text('v 0 0 0\nvt 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvn 0 0 1\n'
                    'f 1/1/1 2/1/1 3//1 -1\n')
    vertices, faces = paintnet.read_obj(path)
    assert vertices.shape == (4, 3)
    np.testing.assert_array_equal(faces, [[0, 1, 2], [0, 2, 3]])
    with pytest.raises(FileNotFoundError, match='missing.obj'):
        paintnet.read_obj(tmp_path / 'missing.obj')


def _tiny_dataset(root):
    """Three hand-made tetrahedra in mm: train a, b; test c; one path each."""
    meshes = {
        'a': np.array([[0, 0, 0], [2000, 0, 0], [0, 2000, 0], [0, 0, 2000]], dtype=float),
        'b': np.array([[-1000, 0, 0], [1000, 0, 0], [0, 3000, 0], [0, 1000, 500]], dtype=float),
        'c': np.array([[0, 0, 0], [100, 0, 0], [0, 100, 0], [0, 0, 100]], dtype=float),
    }
    faces = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    for name, vertices in meshes.items():
        folder = root / 'cuboids' / name
        paintnet.write_sample(folder, vertices / 1000.0, faces,
                              [np.array([[0, 0, 0, 0, 0, -1], [0.1, 0, 0, 0, 0, -1.0]])])
    paintnet.write_split(root, 'cuboids', 'train', ['a', 'b'])
    paintnet.write_split(root, 'cuboids', 'test', ['c'])
    return meshes


def test_scale_factor_by_hand_on_a_tiny_dataset(tmp_path):
    _tiny_dataset(tmp_path)
    # a: mean (0.5, 0.5, 0.5) m, farthest vertex (2, 0, 0): sqrt(1.5^2 + 0.5^2 + 0.5^2).
    # b: mean (0, 1, 0.125) m, farthest vertex (0, 3, 0): sqrt(2^2 + 0.125^2).
    expected = (np.sqrt(2.75) + np.sqrt(4 + 0.125 ** 2)) / 2
    assert paintnet.dataset_scale_factor(tmp_path, ['cuboids']) == pytest.approx(expected)
    stored = json.loads((tmp_path / 'cuboids' / 'train_scale.json').read_text())
    assert stored['count'] == 2
    # The cache follows the split: a changed split is recomputed.
    paintnet.write_split(tmp_path, 'cuboids', 'train', ['a'])
    assert paintnet.dataset_scale_factor(tmp_path, 'cuboids') == pytest.approx(np.sqrt(2.75))


def test_dataset_items_and_collate(tmp_path):
    meshes = _tiny_dataset(tmp_path)
    train = PaintNetDataset(tmp_path, ['cuboids'], num_points=64)
    test = PaintNetDataset(tmp_path, 'cuboids', split='test', num_points=64)
    assert len(train) == 2 and len(test) == 1
    assert test.scale == pytest.approx(train.scale)  # the test split uses the train factor
    item = test[0]
    assert item['name'] == 'c' and item['category'] == 'cuboids'
    np.testing.assert_allclose(item['centre'], meshes['c'].mean(axis=0) / 1000.0)
    assert item['points'].shape == (64, 3) and item['points'].dtype == np.float32
    metres = item['points'] * item['scale'] + item['centre']
    assert metres.min() >= -1e-6 and metres.max() <= 0.1 + 1e-6
    np.testing.assert_allclose(item['paths'][0][:, :3] * item['scale'] + item['centre'],
                               [[0, 0, 0], [0.1, 0, 0]], atol=1e-6)
    np.testing.assert_array_equal(test[0]['points'], item['points'])  # fixed cloud
    redraw = PaintNetDataset(tmp_path, 'cuboids', split='test', num_points=64,
                             resample_each_epoch=True)
    first = redraw[0]['points']
    np.testing.assert_array_equal(redraw[0]['points'], first)
    redraw.set_epoch(1)
    assert not np.array_equal(redraw[0]['points'], first)
    batch = collate_samples([train[0], train[1]])
    assert tuple(batch['points'].shape) == (2, 64, 3)
    assert str(batch['points'].dtype) == 'torch.float32'
    assert len(batch['paths']) == 2 and tuple(batch['paths'][1][0].shape) == (2, 6)
    assert batch['name'] == ['a', 'b'] and len(batch['centre']) == 2


def test_dataset_folder_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match='data set folder not found'):
        PaintNetDataset(tmp_path / 'nope', 'cuboids')
    with pytest.raises(FileNotFoundError, match='category folder not found'):
        PaintNetDataset(tmp_path, 'cuboids')
    (tmp_path / 'cuboids').mkdir()
    with pytest.raises(FileNotFoundError, match=r'train_split.json: split file not found'):
        PaintNetDataset(tmp_path, 'cuboids')
    paintnet.write_split(tmp_path, 'cuboids', 'train', [])
    with pytest.raises(ValueError, match='no train samples'):
        PaintNetDataset(tmp_path, 'cuboids', scale=1.0)
    paintnet.write_split(tmp_path, 'cuboids', 'train', ['ghost'])
    with pytest.raises(FileNotFoundError, match="lists 'ghost'"):
        PaintNetDataset(tmp_path, 'cuboids', scale=1.0)
    (tmp_path / 'cuboids' / 'train_split.json').write_text('{"not": "a list"}')
    with pytest.raises(paintnet.PaintNetFormatError, match='JSON list'):
        paintnet.read_split(tmp_path, 'cuboids', 'train')
    with pytest.raises(FileNotFoundError, match='sample folder not found'):
        paintnet.read_sample(tmp_path / 'cuboids' / 'ghost')


def test_writer_rejects_bad_paths(tmp_path):
    with pytest.raises(ValueError, match='NaN'):
        paintnet.write_trajectory(tmp_path / 't.txt', [np.full((2, 6), np.nan)])
    with pytest.raises(ValueError, match='shape'):
        paintnet.write_trajectory(tmp_path / 't.txt', [np.zeros((2, 5))])
    with pytest.raises(ValueError, match='non-zero'):
        paintnet.write_trajectory(tmp_path / 't.txt', [np.zeros((2, 6))])
