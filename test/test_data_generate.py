"""Tests of ``foldpath gen-data`` / ``show-sample``: format, splits, resuming, the picture."""
import json

from foldpath_ros import cli
from foldpath_ros.data import expert
from foldpath_ros.data import generate
from foldpath_ros.data import paintnet
from foldpath_ros.data import parts
import numpy as np


def test_split_is_interleaved_and_stable():
    flags = [generate.is_test_index(i, 0.25) for i in range(8)]
    assert flags == [False, False, False, True, False, False, False, True]
    assert not any(generate.is_test_index(i, 0.0) for i in range(10))


def test_gen_data_writes_the_paintnet_format_and_resumes(tmp_path):
    out = tmp_path / 'ds'
    argv = ['gen-data', '--category', 'all', '--num', '5', '--seed', '3', '--out', str(out),
            '--test-fraction', '0.2', '--no-progress']
    assert cli.main(argv) == 0
    for category in parts.CATEGORIES:
        train = paintnet.read_split(out, category, 'train')
        test = paintnet.read_split(out, category, 'test')
        assert test == [parts.sample_name(category, 7)]
        assert train == [parts.sample_name(category, s) for s in (3, 4, 5, 6)]
        sample = paintnet.read_sample(out / category / test[0])
        want = expert.expert_paths(parts.make_part(category, 7))
        assert len(sample.paths) == len(want)
        np.testing.assert_allclose(sample.paths[0], want[0], atol=1e-6)
    stored = json.loads((out / 'cuboids' / 'train_scale.json').read_text())
    by_hand = np.mean([np.linalg.norm(v - v.mean(0), axis=1).max() for v in (
        parts.make_part('cuboids', s).mesh.vertices for s in (3, 4, 5, 6))])
    assert abs(stored['mean_max_vertex_distance'] - by_hand) < 1e-9

    # Resume: a finished sample is left alone, a missing one and a stale temp dir are redone.
    kept = out / 'windows' / 'windows_0000004' / 'trajectory.txt'
    mtime = kept.stat().st_mtime_ns
    victim = out / 'shelves' / 'shelves_0000005'
    before = (victim / 'trajectory.txt').read_bytes()
    for f in victim.iterdir():
        f.unlink()
    victim.rmdir()
    stale = out / 'shelves' / '.tmp-shelves_0000006-999'
    stale.mkdir()
    damaged = out / 'containers' / 'containers_0000004'
    (damaged / 'trajectory.txt').unlink()
    assert cli.main(argv) == 0
    assert kept.stat().st_mtime_ns == mtime
    assert (victim / 'trajectory.txt').read_bytes() == before
    assert not stale.exists()
    assert len(paintnet.read_sample(damaged).paths) == 5


def test_gen_data_with_workers_matches_serial(tmp_path):
    base = ['gen-data', '--category', 'windows', '--num', '4', '--no-progress', '--out']
    assert cli.main(base + [str(tmp_path / 'serial')]) == 0
    assert cli.main(base + [str(tmp_path / 'pool'), '--workers', '2']) == 0
    for s in range(4):
        name = parts.sample_name('windows', s)
        for f in ('trajectory.txt', f'{name}.obj'):
            assert ((tmp_path / 'serial' / 'windows' / name / f).read_bytes()
                    == (tmp_path / 'pool' / 'windows' / name / f).read_bytes())


def test_gen_data_and_show_sample_errors(tmp_path, capsys):
    assert cli.main(['gen-data', '--category', 'boats', '--num', '2', '--out',
                     str(tmp_path), '--no-progress']) == 1
    assert 'unknown category' in capsys.readouterr().err
    assert cli.main(['gen-data', '--category', 'cuboids', '--num', '0', '--out',
                     str(tmp_path), '--no-progress']) == 1
    assert cli.main(['show-sample', str(tmp_path / 'nope'), '--out',
                     str(tmp_path / 'x.png')]) == 1
    assert 'sample folder not found' in capsys.readouterr().err


def test_show_sample_draws_a_png(tmp_path):
    part = parts.make_part('shelves', 2)
    folder = tmp_path / 'shelves' / part.name
    paintnet.write_sample(folder, part.mesh.vertices, part.mesh.faces, expert.expert_paths(part))
    png = tmp_path / 'shelf.png'
    assert cli.main(['show-sample', str(folder), '--out', str(png)]) == 0
    data = png.read_bytes()
    assert data[:8] == b'\x89PNG\r\n\x1a\n' and len(data) > 20000
