"""
A model set: a general FoldPath, one fine-tuned per category, and the selector between them.

The paper trains one model per category. A set lets the planner do the same without being told
the part's category: ``X.set.json`` names a general checkpoint (trained on every category),
one specialist checkpoint per category (fine-tuned from it) and a
:class:`~.selector.CategorySelector` fitted on the general model's encoder features.
:meth:`ModelSet.choose` picks the specialist of the most probable category when its
probability reaches the planner's ``category_min_probability``, and the general model
otherwise (a part unlike every category, or between two of them), or the model a caller
names.

::

    {"format": "foldpath_ros.model_set", "format_version": 1,
     "general": "foldpath_small.safetensors",
     "specialists": {"cuboids": "foldpath_small_cuboids.safetensors", ...},
     "selector": {...CategorySelector.to_dict()...},
     "metadata": {...}}

Checkpoint paths are relative to the JSON's folder. Every model of a set must take the same
input (points, waypoints, normalisation scale, canonical pose, centring), so one prepared cloud
serves them all; a set that breaks this, names a missing file or holds a malformed selector
raises :class:`~.checkpoint.CheckpointError` naming the file.
"""
from dataclasses import dataclass
import json
import math
from pathlib import Path

from .checkpoint import CheckpointError, load_checkpoint, read_versioned_json

FORMAT = 'foldpath_ros.model_set'
FORMAT_VERSION = 1
#: A model set's file name ends so (``foldpath_small.set.json``).
SUFFIX = '.set.json'
#: The name of the general model in choices (``category`` setting, :class:`Choice`).
GENERAL = 'general'


def is_model_set(path):
    """Return True when ``path`` names a model set (``X.set.json``) rather than a checkpoint."""
    return str(path).endswith(SUFFIX)


@dataclass(frozen=True)
class Choice:
    """The model :meth:`ModelSet.choose` picked for one cloud, and why."""

    # 'general' or a category name.
    name: str
    # The FoldPath to run.
    model: object
    # {category: probability} from the selector, or None when it did not run.
    probabilities: dict
    # One line: why this model.
    reason: str


def _input_signature(loaded):
    config = loaded.config
    return {'num_points': config.num_points, 'test_waypoints': config.test_waypoints,
            'canonical_pose': loaded.canonical_pose, 'centre': loaded.centre}


@dataclass(frozen=True)
class ModelSet:
    """A loaded model set; see the module docstring."""

    # LoadedCheckpoint of the general model (its encoder feeds the selector).
    general: object
    # {category: LoadedCheckpoint}, in the selector's category order.
    specialists: dict
    # The CategorySelector.
    selector: object
    # The set's JSON path.
    source: str
    # Free-form metadata from the JSON (how the set was made).
    metadata: dict

    @property
    def members(self):
        """Return ``{name: LoadedCheckpoint}``: 'general', then the categories."""
        return {GENERAL: self.general, **self.specialists}

    @property
    def names(self):
        """Return the models' names: 'general', then the categories."""
        return tuple(self.members)

    def model(self, name):
        """Return the FoldPath called ``name`` ('general' or a category); KeyError if none."""
        return self.members[name].model

    def probabilities(self, points):
        """Return the selector's probabilities ``(B, K)`` for normalised ``points`` [B, P, 3]."""
        from .selector import encoder_features

        features = encoder_features(self.general.model, points)  # (B, 2C)
        return self.selector.probabilities(features.double().cpu().numpy())

    def check_category(self, category):
        """Raise ValueError unless ``category`` is 'auto' or names a model of this set."""
        if category != 'auto' and category != GENERAL and category not in self.specialists:
            raise ValueError(f'category {category!r}: this model set ({self.source}) has '
                             f'models {list(self.names)}')

    def choose(self, points, category='auto', min_probability=0.8):
        """
        Return the :class:`Choice` for one normalised cloud ``points`` [1, P, 3].

        ``category`` 'auto' asks the selector: the most probable category's specialist when
        its probability is at least ``min_probability``, else the general model. 'general' or
        a category name picks that model (ValueError if the set has none).
        """
        if category != 'auto':
            self.check_category(category)
            return Choice(category, self.model(category), None, 'named by the category setting')
        threshold = float(min_probability)
        row = self.probabilities(points)[0]  # (K,)
        probabilities = {name: float(p) for name, p in zip(self.selector.categories, row)}
        best = max(probabilities, key=probabilities.get)
        if probabilities[best] >= threshold:
            return Choice(best, self.model(best), probabilities,
                          f'selector: {best} at {probabilities[best]:.2f}')
        return Choice(GENERAL, self.general.model, probabilities,
                      f'selector unsure ({best} at {probabilities[best]:.2f} < '
                      f'{threshold:.2f}): general model')


def _read(path):
    document = read_versioned_json(path, FORMAT, FORMAT_VERSION,
                                   ('general', 'specialists', 'selector'), 'model set')
    if not isinstance(document['specialists'], dict) or not document['specialists']:
        raise CheckpointError(f'{path}: "specialists" must map categories to checkpoints')
    return document


def member_paths(path, document=None):
    """
    Return ``{name: checkpoint path}`` of the set ``path``: 'general', then the categories.

    ``document`` is the set's JSON when already read. The paths are the JSON's, relative to
    its folder; CheckpointError naming the set when one is not a file name.
    """
    document = _read(path) if document is None else document
    named = {GENERAL: document['general'], **document['specialists']}
    for name, member in named.items():
        if not isinstance(member, str) or not member:
            raise CheckpointError(f'{path}: the {name} model must be a checkpoint file name')
    return {name: Path(path).parent / member for name, member in named.items()}


def _load_member(path, name, member, device):
    try:
        return load_checkpoint(member, device=device)
    except CheckpointError as error:
        raise CheckpointError(f'{path}: {name} model: {error}') from None


def load_model_set(path, device='cpu'):
    """Load ``X.set.json`` and every checkpoint it names; a :class:`ModelSet`."""
    from .selector import CategorySelector

    document = _read(path)
    try:
        selector = CategorySelector.from_dict(document['selector'])
    except ValueError as error:
        raise CheckpointError(f'{path}: bad selector: {error}') from None
    if set(selector.categories) != set(document['specialists']):
        raise CheckpointError(f'{path}: the selector chooses among {list(selector.categories)} '
                              f'but the specialists are {list(document["specialists"])}')
    members = member_paths(path, document)
    general = _load_member(path, GENERAL, members[GENERAL], device)
    expected = 2 * general.config.width
    if selector.num_features != expected:
        raise CheckpointError(f'{path}: the selector reads {selector.num_features} features; '
                              f'the general model gives {expected}')
    signature = _input_signature(general)
    specialists = {}
    for category in selector.categories:
        loaded = _load_member(path, category, members[category], device)
        if _input_signature(loaded) != signature or not math.isclose(
                loaded.normalization_scale, general.normalization_scale, rel_tol=1e-9):
            raise CheckpointError(
                f'{path}: the {category} model takes other input than the general one '
                f'({_input_signature(loaded)}, scale {loaded.normalization_scale:g} m, against '
                f'{signature}, scale {general.normalization_scale:g} m)')
        specialists[category] = loaded
    metadata = document.get('metadata', {})
    return ModelSet(general, specialists, selector, str(path),
                    metadata if isinstance(metadata, dict) else {})


def save_model_set(path, general, specialists, selector, metadata=None):
    """
    Write ``X.set.json`` naming ``general`` and ``specialists`` ({category: path}).

    The checkpoints are stored relative to the set's folder (they must lie in it or below).
    Returns the path; the written set is loaded once to check it.
    """
    path = Path(path)
    if not is_model_set(path):
        raise ValueError(f'{path}: a model set file name ends with {SUFFIX}')
    folder = path.parent.resolve()

    def relative(member):
        from .checkpoint import checkpoint_paths

        weights, _ = checkpoint_paths(member)
        try:
            return str(weights.resolve().relative_to(folder))
        except ValueError:
            raise ValueError(f'{member}: a model set member must lie in {folder}') from None

    document = {'format': FORMAT, 'format_version': FORMAT_VERSION,
                'general': relative(general),
                'specialists': {name: relative(member) for name, member in specialists.items()},
                'selector': selector.to_dict(),
                'metadata': dict(metadata or {})}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(document, indent=1) + '\n', encoding='utf-8')
    load_model_set(path)
    return path
