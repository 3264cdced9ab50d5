"""Tests of the streaming procedural data set: item contract, determinism, sharding."""
from foldpath_ros.data import parts
from foldpath_ros.data import streaming
import numpy as np
import pytest
import torch


def test_item_contract_shapes_and_normalisation():
    ds = streaming.StreamingParts(['cuboids', 'shelves'], seed_start=5, num_points=256,
                                  scale=0.8, length=4)
    items = list(ds)
    assert [it['name'] for it in items] == ['cuboids_0000005', 'shelves_0000005',
                                            'cuboids_0000006', 'shelves_0000006']
    for it in items:
        assert it['points'].shape == (256, 3) and it['points'].dtype == np.float32
        assert it['centre'].shape == (3,) and it['centre'].dtype == np.float64
        assert it['scale'] == 0.8
        assert 1 <= len(it['paths']) <= 30
        part = parts.make_part(it['category'], int(it['name'].split('_')[1]))
        np.testing.assert_allclose(it['centre'], part.mesh.vertices.mean(axis=0))
        for p in it['paths']:
            assert p.dtype == np.float32 and p.ndim == 2 and p.shape[1] == 6
            np.testing.assert_allclose(np.linalg.norm(p[:, 3:], axis=1), 1.0, atol=1e-5)
        # Normalised cloud back in metres lies within the part's bounding box.
        metres = it['points'] * it['scale'] + it['centre']
        lo, hi = part.mesh.bounds
        assert np.all(metres >= lo - 1e-5) and np.all(metres <= hi + 1e-5)


def test_items_are_deterministic():
    a = streaming.make_item('windows', 3, 128, 1.0)
    b = streaming.make_item('windows', 3, 128, 1.0)
    np.testing.assert_array_equal(a['points'], b['points'])
    assert len(a['paths']) == len(b['paths'])
    for p, q in zip(a['paths'], b['paths']):
        np.testing.assert_array_equal(p, q)


def test_workers_split_the_stream_without_duplicates():
    ds = streaming.StreamingParts('containers', num_points=64, scale=1.0, length=5)
    loader = torch.utils.data.DataLoader(ds, batch_size=None, num_workers=2)
    names = sorted(it['name'] for it in loader)
    assert names == [f'containers_{i:07d}' for i in range(5)]


def test_scale_factor_matches_hand_computation(monkeypatch):
    monkeypatch.setattr(streaming, 'CALIBRATION_COUNT', 3)
    streaming._category_distances.cache_clear()
    try:
        distances = []
        for seed in range(streaming.CALIBRATION_SEED_START, streaming.CALIBRATION_SEED_START + 3):
            v = parts.make_part('cuboids', seed).mesh.vertices
            distances.append(max(np.linalg.norm(x - v.mean(axis=0)) for x in v))
        expected = sum(distances) / 3
        assert streaming.procedural_scale_factor(['cuboids']) == pytest.approx(expected)
    finally:
        streaming._category_distances.cache_clear()


def test_bad_arguments_are_rejected():
    with pytest.raises(ValueError, match='unknown category'):
        streaming.StreamingParts(['boats'], scale=1.0)
    with pytest.raises(ValueError, match='calibration'):
        streaming.StreamingParts('cuboids', seed_start=streaming.CALIBRATION_SEED_START - 1,
                                 scale=1.0, length=10)
    with pytest.raises(ValueError, match='calibration'):
        streaming.StreamingParts('cuboids', seed_start=streaming.CALIBRATION_SEED_START + 5,
                                 scale=1.0)
    assert streaming.StreamingParts('cuboids', scale=1.0).length is None  # the defaults work
    with pytest.raises(ValueError, match='num_points'):
        streaming.StreamingParts('cuboids', num_points=0, scale=1.0)


def test_surface_centre_option_matches_the_cloud_mean():
    item = streaming.make_item('shelves', 4, 20000, 1.0, centre='surface')
    # A uniform surface sample's mean is the surface centroid (to sampling noise) ...
    assert np.abs(item['points'].mean(axis=0)).max() < 0.01
    vertex_item = streaming.make_item('shelves', 4, 16, 1.0)
    part = parts.make_part('shelves', 4)
    np.testing.assert_allclose(vertex_item['centre'], part.mesh.vertices.mean(axis=0))
    with pytest.raises(ValueError, match='centre'):
        streaming.StreamingParts('cuboids', scale=1.0, centre='middle')
