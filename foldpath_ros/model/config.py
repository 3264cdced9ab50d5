"""
Architecture configuration of FoldPath: one frozen dataclass per component.

Every dataclass validates itself in ``__post_init__`` and raises :class:`ValueError` naming the
offending field, so a bad YAML preset or checkpoint fails at load time, not deep inside a
forward pass. :func:`model_config_from_dict` / :func:`model_config_to_dict` convert to and from
the plain mappings stored in ``configs/*.yaml`` (under their ``model:`` key) and in checkpoint
JSON files. All lengths (radii) are in the network's normalised space (metres divided by the
dataset scale factor, so a part spans roughly [-1, 1]).
"""
from dataclasses import asdict, dataclass, field, fields
import functools
from pathlib import Path

from foldpath_ros.checks import check, Rule

ACTIVATIONS = ('relu', 'siren', 'finer')
CONDITIONINGS = ('modulation', 'concat')
HEAD_KINDS = ('implicit', 'pathwise')
NORMS = ('layer', 'none')


# What a size, a scale and a named option accept (foldpath_ros.checks: the one number check).
COUNT = Rule('a count', 'int', low=1)
POSITIVE = Rule('a positive number', 'double', positive=True)


def _choice(name, value, choices):
    check(name, value, Rule('a named option', 'string', choices=choices))


def _channels(name, value):
    if not isinstance(value, tuple) or not value:
        raise ValueError(f'{name} must be a non-empty list of channel counts, got {value!r}')
    for width in value:
        check(name, width, COUNT)


@dataclass(frozen=True)
class SetAbstractionConfig:
    """One PointNet++ set-abstraction level: FPS centroids, ball query, shared MLP, max-pool."""

    # Centroids chosen by farthest point sampling from the previous level's points.
    num_centroids: int
    # Ball-query radius (normalised units); neighbours farther than this are replaced by the
    # centroid itself.
    radius: float
    # Neighbours gathered per centroid (the nearest ones inside the ball).
    num_neighbours: int
    # Output widths of the shared point-wise MLP (Linear, norm, ReLU per entry).
    channels: tuple

    def __post_init__(self):
        """Validate every field."""
        object.__setattr__(self, 'channels', tuple(self.channels))
        check('set_abstraction.num_centroids', self.num_centroids, COUNT)
        check('set_abstraction.radius', self.radius, POSITIVE)
        check('set_abstraction.num_neighbours', self.num_neighbours, COUNT)
        _channels('set_abstraction.channels', self.channels)


@dataclass(frozen=True)
class EncoderConfig:
    """
    PointNet++ encoder: set abstraction down, feature propagation part of the way up.

    The visual features ``z`` live on the points of set-abstraction level
    ``len(set_abstraction) - 1 - len(propagation)`` (the paper drops the last propagation
    layers so that ``z`` has 256 tokens rather than one per input point).
    """

    # Set-abstraction levels, finest first; centroid counts must strictly decrease.
    set_abstraction: tuple
    # Feature-propagation MLP widths, one entry per FP layer, applied coarsest first; each FP
    # layer interpolates (3-NN) onto the next finer SA level and concatenates its features.
    propagation: tuple = ()
    # Normalisation inside the shared MLPs: 'layer' (LayerNorm, batch-size independent, so
    # batch-1 inference matches training) or 'none'.
    norm: str = 'layer'

    def __post_init__(self):
        """Validate every field (levels may be given as mappings, e.g. from YAML)."""
        levels = tuple(level if isinstance(level, SetAbstractionConfig)
                       else _from_mapping(SetAbstractionConfig, level, 'encoder.set_abstraction')
                       for level in self.set_abstraction)
        object.__setattr__(self, 'set_abstraction', levels)
        object.__setattr__(self, 'propagation', tuple(tuple(p) for p in self.propagation))
        if not levels:
            raise ValueError('encoder.set_abstraction needs at least one level')
        counts = [level.num_centroids for level in levels]
        if any(b >= a for a, b in zip(counts, counts[1:])):
            raise ValueError('encoder.set_abstraction centroid counts must strictly decrease, '
                             f'got {counts}')
        if len(self.propagation) >= len(levels):
            raise ValueError(f'encoder.propagation has {len(self.propagation)} layers; at most '
                             f'{len(levels) - 1} fit {len(levels)} set-abstraction levels')
        for channels in self.propagation:
            _channels('encoder.propagation', channels)
        _choice('encoder.norm', self.norm, NORMS)

    @property
    def num_tokens(self):
        """Return the number of visual-feature tokens ``z`` the encoder outputs."""
        return self.set_abstraction[len(self.set_abstraction) - 1
                                    - len(self.propagation)].num_centroids


@dataclass(frozen=True)
class DecoderConfig:
    """Transformer decoder over the learned path queries (self-attention, then cross-attention)."""

    # Decoder layers; each is self-attention over queries, cross-attention to z, FFN.
    num_layers: int = 4
    # Attention heads; must divide the model width C.
    num_heads: int = 4
    # Hidden width of each layer's feed-forward block.
    ffn_dim: int = 1024
    # Dropout inside the decoder (0 for deterministic training runs).
    dropout: float = 0.0

    def __post_init__(self):
        """Validate every field."""
        for name in ('num_layers', 'num_heads', 'ffn_dim'):
            check(f'decoder.{name}', getattr(self, name), COUNT)
        if not (isinstance(self.dropout, (int, float)) and 0.0 <= self.dropout < 1.0):
            raise ValueError(f'decoder.dropout must lie in [0, 1), got {self.dropout!r}')


@dataclass(frozen=True)
class PathHeadConfig:
    """Path head: the implicit (neural-field) head of FoldPath or the Path-wise baseline."""

    # 'implicit': the conditioned neural field x(s) (FoldPath); 'pathwise': each query
    # regresses `pathwise_waypoints` fixed poses directly, interpolated at s (baseline).
    kind: str = 'implicit'
    # Hidden width H of the head (the paper's medium setting: 512).
    hidden_dim: int = 512
    # Number of blocks L (implicit head) or hidden layers (path-wise MLP).
    num_layers: int = 4
    # Activation of the implicit head: 'relu' (Linear, ReLU, LayerNorm), 'siren' (sin(w0 x)),
    # 'finer' (sin(w0 (|x|+1) x), scale detached).
    activation: str = 'finer'
    # How the path prototype conditions the head: 'modulation' (h^l multiplies each block's
    # output) or 'concat' (FoldingNet-style: a reduced codeword is concatenated to every
    # block's input).
    conditioning: str = 'modulation'
    # Frequency factor w0 of siren/finer activations (both papers use 30).
    omega0: float = 30.0
    # Finer only: the first layer's bias is drawn from U(-k, k) with this k; None keeps the
    # siren-style default bias initialisation.
    first_bias_scale: float = None
    # Concat conditioning only: width the prototype is reduced to before concatenation.
    concat_code_dim: int = 32
    # Path-wise only: fixed number of waypoints each query regresses.
    pathwise_waypoints: int = 64

    def __post_init__(self):
        """Validate every field."""
        _choice('head.kind', self.kind, HEAD_KINDS)
        _choice('head.activation', self.activation, ACTIVATIONS)
        _choice('head.conditioning', self.conditioning, CONDITIONINGS)
        for name in ('hidden_dim', 'num_layers', 'concat_code_dim', 'pathwise_waypoints'):
            check(f'head.{name}', getattr(self, name), COUNT)
        check('head.omega0', self.omega0, POSITIVE)
        if self.first_bias_scale is not None:
            check('head.first_bias_scale', self.first_bias_scale, POSITIVE)
        if self.pathwise_waypoints < 2:
            raise ValueError('head.pathwise_waypoints must be at least 2, '
                             f'got {self.pathwise_waypoints}')


@dataclass(frozen=True)
class FoldPathConfig:
    """The whole network: sizes shared by several components plus one config per component."""

    # Input points P the cloud is sampled to (FPS at run time, surface sampling in training).
    num_points: int = 5120
    # Learned path queries N (upper bound on the paths one part can get).
    num_queries: int = 40
    # Model width C: visual-feature channels, query and prototype width.
    width: int = 384
    # Waypoints T per path during training (the loop may vary T with path length).
    train_waypoints: int = 64
    # Waypoints T per path at test time / in the planner.
    test_waypoints: int = 384
    encoder: EncoderConfig = None
    decoder: DecoderConfig = field(default_factory=DecoderConfig)
    head: PathHeadConfig = field(default_factory=PathHeadConfig)

    def __post_init__(self):
        """Validate every field and cross-component constraint."""
        for name in ('num_points', 'num_queries', 'width', 'train_waypoints',
                     'test_waypoints'):
            check(f'model.{name}', getattr(self, name), COUNT)
        if self.encoder is None:
            raise ValueError('model.encoder is required')
        if not isinstance(self.encoder, EncoderConfig):
            object.__setattr__(self, 'encoder',
                               _from_mapping(EncoderConfig, self.encoder, 'model.encoder'))
        if not isinstance(self.decoder, DecoderConfig):
            object.__setattr__(self, 'decoder',
                               _from_mapping(DecoderConfig, self.decoder, 'model.decoder'))
        if not isinstance(self.head, PathHeadConfig):
            object.__setattr__(self, 'head',
                               _from_mapping(PathHeadConfig, self.head, 'model.head'))
        first = self.encoder.set_abstraction[0].num_centroids
        if first > self.num_points:
            raise ValueError(f'encoder.set_abstraction[0].num_centroids ({first}) exceeds '
                             f'model.num_points ({self.num_points})')
        if self.width % self.decoder.num_heads:
            raise ValueError(f'model.width ({self.width}) must be divisible by '
                             f'decoder.num_heads ({self.decoder.num_heads})')

    @property
    def num_tokens(self):
        """Return the number of visual-feature tokens z (256 in the paper)."""
        return self.encoder.num_tokens


def _from_mapping(cls, mapping, where):
    """Build dataclass ``cls`` from a mapping, refusing unknown or missing keys."""
    if isinstance(mapping, cls):
        return mapping
    if not isinstance(mapping, dict):
        raise ValueError(f'{where} must be a mapping, got {type(mapping).__name__}')
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(mapping) - known)
    if unknown:
        raise ValueError(f'{where}: unknown field(s) {unknown}; known: {sorted(known)}')
    try:
        return cls(**mapping)
    except TypeError as error:  # a required field is missing
        raise ValueError(f'{where}: {error}') from None


def model_config_from_dict(mapping):
    """Return a validated :class:`FoldPathConfig` from a plain mapping (YAML/JSON)."""
    return _from_mapping(FoldPathConfig, mapping, 'model')


def model_config_to_dict(config):
    """Return ``config`` as plain lists/dicts/numbers, the inverse of model_config_from_dict."""
    def plain(value):
        if isinstance(value, dict):
            return {key: plain(item) for key, item in value.items()}
        if isinstance(value, (list, tuple)):
            return [plain(item) for item in value]
        return value
    return plain(asdict(config))


def _deep_merge(base, override):
    """Return ``base`` with ``override`` merged in: mappings recursively, the rest replaced."""
    merged = dict(base)
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = _deep_merge(merged[key], value)
        else:
            merged[key] = value
    return merged


@functools.lru_cache(maxsize=1)
def _yaml_loader():
    """Return a ``yaml.SafeLoader`` subclass that reads floats as YAML 1.2 does (built once)."""
    import re

    import yaml

    class Loader(yaml.SafeLoader):
        pass

    Loader.add_implicit_resolver(
        'tag:yaml.org,2002:float',
        re.compile(r'^[-+]?(?:[0-9][0-9_]*\.[0-9_]*(?:[eE][-+]?[0-9]+)?'
                   r'|[0-9][0-9_]*[eE][-+]?[0-9]+|\.[0-9_]+(?:[eE][-+]?[0-9]+)?'
                   r'|\.(?:inf|Inf|INF)|[-+]\.(?:inf|Inf|INF)|\.(?:nan|NaN|NAN))$'),
        list('-+0123456789.'))
    return Loader


def load_yaml(text):
    """
    Return the YAML document ``text``, numbers read as YAML 1.2 reads them.

    PyYAML follows YAML 1.1, where ``5e-5`` and ``1e3`` (no dot) are strings; a learning rate
    written that way would reach the config as text. Here any plain scalar that is a decimal
    float (``5e-5``, ``1E3``, ``.5``) is a float. Raises ``yaml.YAMLError`` as ``safe_load``.
    """
    import yaml

    return yaml.load(text, Loader=_yaml_loader())  # noqa: S506 (a SafeLoader subclass)


def _read_yaml_document(path, chain=()):
    import yaml

    path = Path(path)
    if path.resolve() in chain:
        raise ValueError(f'{path}: "base:" chain loops back to itself')
    try:
        document = load_yaml(path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f'config file not found: {path}') from None
    except yaml.YAMLError as error:
        raise ValueError(f'{path}: not valid YAML: {error}') from None
    if not isinstance(document, dict):
        raise ValueError(f'{path}: expected a mapping with a "model:" section')
    base = document.pop('base', None)
    if base is None:
        return document
    if not isinstance(base, str):
        raise ValueError(f'{path}: "base:" must be a file name, got {base!r}')
    parent = _read_yaml_document(path.parent / base, chain + (path.resolve(),))
    return _deep_merge(parent, document)


def load_config_file(path):
    """
    Read a YAML preset and return ``(FoldPathConfig, rest)``.

    ``rest`` is the document without its ``model:`` section (e.g. the ``train:`` section the
    training code interprets). A preset may start from another one with ``base: other.yaml``
    (relative to its own folder); its sections are then merged into the base's, mapping by
    mapping (lists and values replace). Errors name the file.
    """
    path = Path(path)
    document = _read_yaml_document(path)
    if 'model' not in document:
        raise ValueError(f'{path}: expected a mapping with a "model:" section')
    try:
        config = model_config_from_dict(document['model'])
    except ValueError as error:
        raise ValueError(f'{path}: {error}') from None
    rest = {key: value for key, value in document.items() if key != 'model'}
    return config, rest
