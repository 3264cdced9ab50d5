"""Model configs: every shipped preset parses and builds; bad values name their field."""
from pathlib import Path

from foldpath_ros.model.config import FoldPathConfig, load_config_file
from foldpath_ros.model.config import model_config_from_dict, model_config_to_dict
from foldpath_ros.model.foldpath import build_model
import pytest
import yaml

CONFIGS = sorted((Path(__file__).resolve().parents[1] / 'configs').glob('*.yaml'))


def test_presets_exist():
    """The paper and small presets ship."""
    assert {'paper.yaml', 'small.yaml'} <= {path.name for path in CONFIGS}


@pytest.mark.parametrize('path', CONFIGS, ids=lambda p: p.name)
def test_every_preset_parses_round_trips_and_builds(path):
    """Each configs/*.yaml gives a valid config that survives to_dict/from_dict and builds."""
    config, rest = load_config_file(path)
    assert isinstance(config, FoldPathConfig)
    assert isinstance(rest, dict)
    assert model_config_from_dict(model_config_to_dict(config)) == config
    assert config.num_tokens <= config.num_points
    model = build_model(config)
    assert model.decoder.queries.shape == (config.num_queries, config.width)


def test_paper_preset_matches_the_paper():
    """C=384, N=40, L=4, H=512, 5120 points, T=64/384, 256 visual tokens, 4x4 decoder."""
    config, _ = load_config_file(CONFIGS[0].with_name('paper.yaml'))
    assert (config.width, config.num_queries, config.num_points) == (384, 40, 5120)
    assert (config.head.num_layers, config.head.hidden_dim) == (4, 512)
    assert (config.train_waypoints, config.test_waypoints) == (64, 384)
    assert config.num_tokens == 256
    assert (config.decoder.num_layers, config.decoder.num_heads) == (4, 4)
    assert config.head.conditioning == 'modulation' and config.head.kind == 'implicit'


def small_dict():
    """Return the small preset's model section as a plain dict."""
    return model_config_to_dict(load_config_file(CONFIGS[0].with_name('small.yaml'))[0])


@pytest.mark.parametrize('edit,message', [
    (lambda d: d.update(width=-3), 'model.width must be an integer >= 1'),
    (lambda d: d.update(num_queries=2.5), 'model.num_queries must be an integer >= 1'),
    (lambda d: d.update(width=130), 'divisible by decoder.num_heads'),
    (lambda d: d.update(num_points=100), r'num_centroids \(512\) exceeds model.num_points'),
    (lambda d: d['encoder']['set_abstraction'][1].update(radius=0.0), 'radius must be a pos'),
    (lambda d: d['encoder']['set_abstraction'][1].update(num_centroids=600), 'strictly decr'),
    (lambda d: d['encoder']['set_abstraction'][0].update(channels=[]), 'channels must be'),
    (lambda d: d['encoder'].update(propagation=[[8], [8], [8]]), 'at most 2 fit 3'),
    (lambda d: d['encoder'].update(norm='batch'), 'encoder.norm must be one of'),
    (lambda d: d['decoder'].update(dropout=1.0), r'decoder.dropout must lie in \[0, 1\)'),
    (lambda d: d['head'].update(conditioning='film'), 'head.conditioning must be one of'),
    (lambda d: d['head'].update(omega0=float('nan')), 'head.omega0 must be a positive'),
    (lambda d: d['head'].update(pathwise_waypoints=1), 'at least 2'),
    (lambda d: d['head'].update(depth=3), r"model.head: unknown field\(s\) \['depth'\]"),
    (lambda d: d.pop('encoder'), 'model.encoder is required'),
    (lambda d: d['encoder']['set_abstraction'][0].pop('radius'), 'missing 1 required'),
])
def test_bad_values_name_the_field(edit, message):
    """Every validation failure is a ValueError naming the field."""
    document = small_dict()
    edit(document)
    with pytest.raises(ValueError, match=message):
        model_config_from_dict(document)


def test_config_file_errors_name_the_file(tmp_path):
    """Missing file, bad YAML, no model section and bad fields all name the file."""
    with pytest.raises(FileNotFoundError, match='absent.yaml'):
        load_config_file(tmp_path / 'absent.yaml')
    bad = tmp_path / 'bad.yaml'
    bad.write_text('model: [unclosed\n')
    with pytest.raises(ValueError, match='bad.yaml: not valid YAML'):
        load_config_file(bad)
    bad.write_text('train: {batch_size: 4}\n')
    with pytest.raises(ValueError, match='bad.yaml: expected a mapping with a "model:"'):
        load_config_file(bad)
    document = {'model': small_dict(), 'train': {'batch_size': 4}}
    document['model']['head']['activation'] = 'gelu'
    bad.write_text(yaml.safe_dump(document))
    with pytest.raises(ValueError, match='bad.yaml: head.activation must be one of'):
        load_config_file(bad)


def test_configs_are_frozen():
    """Configs are immutable values (safe to share between model, checkpoint and trainer)."""
    config = model_config_from_dict(small_dict())
    with pytest.raises(AttributeError):
        config.width = 64


def test_base_presets_merge_and_loops_are_refused(tmp_path):
    """``base:`` merges mappings recursively (lists replace); a loop is a clear error."""
    base = {'model': small_dict(), 'train': {'batch_size': 16, 'lr': 0.1}}
    (tmp_path / 'base.yaml').write_text(yaml.safe_dump(base))
    (tmp_path / 'child.yaml').write_text(yaml.safe_dump({
        'base': 'base.yaml', 'model': {'head': {'activation': 'relu'}, 'encoder': {
            'propagation': []}}, 'train': {'lr': 0.2}}))
    config, rest = load_config_file(tmp_path / 'child.yaml')
    assert config.head.activation == 'relu' and config.head.hidden_dim == 256
    assert config.encoder.propagation == () and config.num_tokens == 64
    assert rest == {'train': {'batch_size': 16, 'lr': 0.2}}
    (tmp_path / 'a.yaml').write_text('base: b.yaml\n')
    (tmp_path / 'b.yaml').write_text('base: a.yaml\n')
    with pytest.raises(ValueError, match='loops back'):
        load_config_file(tmp_path / 'a.yaml')
    (tmp_path / 'c.yaml').write_text('base: missing.yaml\n')
    with pytest.raises(FileNotFoundError, match='missing.yaml'):
        load_config_file(tmp_path / 'c.yaml')


def test_numbers_read_as_yaml_1_2_reads_them(tmp_path):
    """``lr: 5e-5`` (no dot: a string to PyYAML's YAML 1.1) is a float; words stay words."""
    from foldpath_ros.model.config import load_yaml

    assert load_yaml('a: 5e-5\nb: 1.5e-4\nc: 1E3\nd: .5\ne: 12\nf: e5\ng: 1e\nh: .inf') == {
        'a': 5e-5, 'b': 1.5e-4, 'c': 1000.0, 'd': 0.5, 'e': 12, 'f': 'e5', 'g': '1e',
        'h': float('inf')}
    assert yaml.safe_load('a: 5e-5') == {'a': '5e-5'}  # the trap load_yaml removes
    (tmp_path / 'lr.yaml').write_text(yaml.safe_dump({'model': small_dict()}) +
                                      'train:\n  lr: 5e-5\n')
    _, rest = load_config_file(tmp_path / 'lr.yaml')
    assert rest == {'train': {'lr': 5e-5}}
