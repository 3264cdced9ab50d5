"""Checkpoints: save -> load round trip, and every kind of bad file refused with its path."""
import json
import pickle

from foldpath_ros.model.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from foldpath_ros.model.config import model_config_from_dict
from foldpath_ros.model.foldpath import build_model
import pytest
from safetensors.torch import load_file, save_file
import torch

TINY = {
    'num_points': 64, 'num_queries': 4, 'width': 16, 'train_waypoints': 8,
    'test_waypoints': 16,
    'encoder': {'set_abstraction': [
        {'num_centroids': 16, 'radius': 0.5, 'num_neighbours': 8, 'channels': [8, 16]}]},
    'decoder': {'num_layers': 1, 'num_heads': 2, 'ffn_dim': 16},
    'head': {'hidden_dim': 16, 'num_layers': 2, 'activation': 'finer'},
}


@pytest.fixture
def saved(tmp_path):
    """Save a seeded tiny model; return (model, stem)."""
    torch.manual_seed(0)
    model = build_model(model_config_from_dict(TINY)).eval()
    save_checkpoint(tmp_path / 'ckpt', model, normalization_scale=0.75,
                    categories=['cuboids', 'windows'], metadata={'epoch': 7, 'loss': 0.5})
    return model, tmp_path / 'ckpt'


def test_round_trip_gives_identical_outputs(saved):
    """Loading from either file name rebuilds the same model: bit-identical outputs."""
    model, stem = saved
    points = torch.rand(2, 64, 3) * 2 - 1
    s = torch.linspace(-1, 1, 9)
    for name in (stem, stem.with_suffix('.json'), stem.with_name('ckpt.safetensors')):
        loaded = load_checkpoint(name)
        assert not loaded.model.training
        assert loaded.config == model.config
        assert loaded.normalization_scale == 0.75
        assert loaded.categories == ('cuboids', 'windows')
        assert loaded.metadata['epoch'] == 7 and loaded.metadata['loss'] == 0.5
        assert set(loaded.metadata['versions']) == {'torch', 'numpy', 'foldpath_ros'}
        with torch.no_grad():
            for a, b in zip(model(points, s), loaded.model(points, s)):
                assert torch.equal(a, b)


def test_json_is_plain_and_self_describing(saved):
    """The JSON holds the architecture, scale, categories and versions as plain values."""
    _, stem = saved
    document = json.loads(stem.with_suffix('.json').read_text())
    assert document['model']['width'] == 16
    assert document['model']['encoder']['set_abstraction'][0]['radius'] == 0.5
    assert document['normalization_scale'] == 0.75
    assert document['versions']['torch'] == torch.__version__


def rewrite_json(stem, change):
    """Apply ``change`` to the checkpoint's JSON document and write it back."""
    path = stem.with_suffix('.json')
    document = json.loads(path.read_text())
    change(document)
    path.write_text(json.dumps(document))


def test_missing_files_are_refused(saved):
    """A missing JSON or weights file is a CheckpointError (a ValueError) naming the file."""
    _, stem = saved
    stem.with_name('ckpt.safetensors').unlink()
    with pytest.raises(CheckpointError, match='ckpt.safetensors: checkpoint weights not found'):
        load_checkpoint(stem)
    stem.with_suffix('.json').unlink()
    with pytest.raises(ValueError, match='ckpt.json: checkpoint config'):
        load_checkpoint(stem)


@pytest.mark.parametrize('content,message', [
    (b'{"format": "foldpath_ros.checkp', 'not valid JSON'),
    (b'\xff\xfe\x00', 'not valid JSON'),
    (b'[1, 2]', 'not a foldpath_ros checkpoint'),
])
def test_bad_json_is_refused(saved, content, message):
    """Truncated, binary or foreign JSON is refused with the JSON path."""
    _, stem = saved
    stem.with_suffix('.json').write_bytes(content)
    with pytest.raises(CheckpointError, match=f'ckpt.json: {message}'):
        load_checkpoint(stem)


@pytest.mark.parametrize('change,message', [
    (lambda d: d.pop('normalization_scale'), 'missing field "normalization_scale"'),
    (lambda d: d.update(normalization_scale=-1.0), 'normalization_scale must be a positive'),
    (lambda d: d.update(categories='cuboids'), 'categories must be a list'),
    (lambda d: d.update(format_version=99), 'unsupported format_version 99'),
    (lambda d: d['model'].update(width=0), 'bad architecture: model.width must be an integer'),
    (lambda d: d['model']['head'].update(activation='tanh'), 'head.activation must be one of'),
    (lambda d: d['model'].update(colour='red'), r"unknown field\(s\) \['colour'\]"),
])
def test_bad_fields_are_refused(saved, change, message):
    """A JSON with a missing, invalid or unknown field is refused, naming it."""
    _, stem = saved
    rewrite_json(stem, change)
    with pytest.raises(CheckpointError, match=message):
        load_checkpoint(stem)


def test_architecture_mismatch_is_refused(saved):
    """Weights that do not fit the declared architecture: shape mismatch, named tensor."""
    _, stem = saved
    rewrite_json(stem, lambda d: d['model']['head'].update(hidden_dim=24))
    with pytest.raises(CheckpointError, match=r'ckpt.safetensors: tensor head\.\S+ has shape'):
        load_checkpoint(stem)


@pytest.mark.parametrize('edit,message', [
    (lambda t: t.pop('confidence_head.mlp.0.weight'), r"missing \['confidence_head.mlp.0"),
    (lambda t: t.update(extra=torch.zeros(2)), r"unexpected \['extra'\]"),
    (lambda t: t['head.output.bias'].fill_(float('nan')), 'holds non-finite values'),
    (lambda t: t.update({'head.output.bias': t['head.output.bias'].double()}), 'has dtype'),
])
def test_tampered_weights_are_refused(saved, edit, message):
    """Missing, extra, non-finite or retyped tensors are refused with the weights path."""
    _, stem = saved
    weights = stem.with_name('ckpt.safetensors')
    tensors = load_file(str(weights))
    edit(tensors)
    save_file(tensors, str(weights))
    with pytest.raises(CheckpointError, match=f'ckpt.safetensors: .*{message}'):
        load_checkpoint(stem)


def test_corrupt_and_pickled_weights_are_refused(saved, tmp_path):
    """A truncated file, garbage, or a pickle renamed .safetensors is refused, never run."""
    model, stem = saved
    weights = stem.with_name('ckpt.safetensors')
    data = weights.read_bytes()
    weights.write_bytes(data[:len(data) // 2])
    with pytest.raises(CheckpointError, match='ckpt.safetensors: unreadable safetensors'):
        load_checkpoint(stem)
    marker = tmp_path / 'pickle_ran'

    class Payload:
        def __reduce__(self):
            return (open, (str(marker), 'w'))

    weights.write_bytes(pickle.dumps(Payload()))
    with pytest.raises(CheckpointError, match='unreadable safetensors'):
        load_checkpoint(stem)
    assert not marker.exists()
    torch.save(model.state_dict(), weights)
    with pytest.raises(CheckpointError, match='unreadable safetensors'):
        load_checkpoint(stem)


def test_save_refuses_bad_arguments(tmp_path):
    """Bad scale, a bare string of categories or unserialisable metadata: ValueError."""
    model = build_model(model_config_from_dict(TINY))
    with pytest.raises(ValueError, match='normalization_scale'):
        save_checkpoint(tmp_path / 'a', model, normalization_scale=0.0, categories=[])
    with pytest.raises(ValueError, match='categories'):
        save_checkpoint(tmp_path / 'a', model, normalization_scale=1.0, categories='cuboids')
    with pytest.raises(ValueError, match='not JSON-serialisable'):
        save_checkpoint(tmp_path / 'a', model, normalization_scale=1.0, categories=[],
                        metadata={'when': object()})
    assert not list(tmp_path.iterdir())  # nothing half-written
