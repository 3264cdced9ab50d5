"""
Training settings: :class:`TrainConfig`, the ``train:`` section of a preset, validated on creation.

The run folder's ``run_config.json`` stores it (:meth:`TrainConfig.to_dict`); a resumed run must
keep it, except the fields in :data:`RESUME_FREE`, which change how a run is watched and fed,
not its results.
"""
from dataclasses import asdict, dataclass, field, fields

from foldpath_ros.checks import check, Rule
from foldpath_ros.model.config import COUNT, POSITIVE

from .augment import AugmentConfig
from .criterion import CONFIDENCE_TARGETS, LossWeights, SetCriterion
from .waypoints import S_SAMPLINGS

# What the numeric fields accept (foldpath_ros.checks: the one number check).
_OPTIONAL_COUNT = Rule('a count or null', 'int', low=1, optional=True)
_INDEX = Rule('a count from 0', 'int', low=0)
_NON_NEGATIVE = Rule('a number >= 0', 'double', low=0.0)
_LEARNING_RATE = Rule('a number in (0, 1)', 'double', 0.0, 1.0, positive=True)
# train-config fields that may change on resume without changing the results
#: What ``train.trainable`` accepts.
TRAINABLE = ('all', 'confidence_head')
RESUME_FREE = ('workers', 'log_every', 'checkpoint_every', 'checkpoint_minutes')


@dataclass(frozen=True)
class TrainConfig:
    """Training hyper-parameters (the ``train:`` section of a preset), validated on creation."""

    # Global batch size (split evenly across DDP ranks).
    batch_size: int = 16
    # Epochs over the training set (streaming: of `stream_epoch_size` parts).
    epochs: int = 200
    # If set, stop after this many optimizer steps (the cosine schedule spans them).
    max_steps: int = None
    # Adam learning rate, annealed by a cosine to `lr_min` over the run.
    lr: float = 3e-4
    lr_min: float = 1e-8
    # Linear warm-up from lr / warmup_steps to lr over the first steps, then the cosine over
    # the rest (0: the cosine from step 1), against the large first steps of a warm start's
    # fresh Adam moments. (Measured on a shelves warm start: 200 steps did not remove the
    # restart dip of the held-out curve; see the model card.)
    warmup_steps: int = 0
    weight_decay: float = 0.0
    # Max global gradient norm (0 disables clipping).
    grad_clip: float = 1.0
    # How s is drawn each step: 'uniform' (sorted U[-1, 1], the paper's choice),
    # 'equispaced' (linspace), 'noisy' (equispaced + U(-half spacing, +half spacing)).
    s_sampling: str = 'uniform'
    # T follows the longest GT path of the batch: T = clamp(ceil(length_m / spacing) + 1,
    # t_min, t_max). None disables it (T = model.train_waypoints every step). The cap keeps
    # the CPU cost (linear in T) bounded: procedural rasters run to tens of metres, and with
    # s drawn afresh every step the U-turns are sampled across steps even when one step's
    # spacing exceeds 3 cm.
    waypoint_spacing_m: float = 0.03
    t_min: int = 32
    t_max: int = 64
    # Match on this many of the T samples (evenly picked, ends included) with the path head
    # run for every query without gradient, then run the head with gradient for the matched
    # queries only (their poses are all the path loss needs). None: paper-exact (head on every
    # query at all T, matching on all T).
    match_waypoints: int = 16
    # Loss settings (see foldpath_ros.train.criterion).
    points_weight: float = 1.0
    confidence_weight: float = 1.0
    # Weight of the shape term (the paths' symmetric distance as curves, no common s; see
    # foldpath_ros.train.criterion). 0: the paper's loss, and the term is not computed.
    shape_weight: float = 0.0
    focal_gamma: float = 2.0
    focal_alpha: float = None
    confidence_target: str = 'binary'
    # Which weights train: 'all', or 'confidence_head' (everything else frozen: the paths stay
    # exactly those of the --init checkpoint and only their ranking learns, e.g. a new
    # confidence_target on a trained model; the frozen part runs without autograd).
    trainable: str = 'all'
    # Augmentations (see foldpath_ros.train.augment).
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    # Logging / evaluation / checkpoints.
    log_every: int = 10
    eval_every: int = None          # steps; None = once per epoch
    checkpoint_every: int = 500     # steps
    checkpoint_minutes: float = 10.0
    # Held-out evaluation set: this many fixed parts.
    heldout_size: int = 64
    # Stop when the held-out loss has not improved for this many evaluations (0 = never).
    patience: int = 0
    # Data loading.
    workers: int = 1
    seed: int = 0
    # Streaming data (`--data stream`): categories, parts per "epoch", seed ranges.
    categories: tuple = ('cuboids', 'windows', 'shelves', 'containers')
    stream_epoch_size: int = 4096
    stream_seed_start: int = 10_000_000
    heldout_seed_start: int = 500_000_000
    # Where clouds and paths are centred before scaling: 'vertices' (mesh-vertex mean, the
    # PaintNet convention) or 'surface' (area-weighted surface centroid, which is what the
    # planner's run-time centring on the scanned cloud's mean estimates; they differ by a few
    # cm on windows and shelves). Stored in the checkpoint metadata with the rest.
    centre: str = 'vertices'
    # Turn every sample (after augmentation) and every held-out part into the canonical yaw
    # computed from its cloud (foldpath_ros.data.canonical); evaluation and the planner do the
    # same for a checkpoint trained so. False for runs and checkpoints made before it existed.
    canonical_pose: bool = False

    def __post_init__(self):
        """Validate every field; errors name the ``train.<field>``."""
        if self.centre not in ('vertices', 'surface'):
            raise ValueError(f"train.centre must be 'vertices' or 'surface', got {self.centre!r}")
        if not isinstance(self.augment, AugmentConfig):
            if not isinstance(self.augment, dict):
                raise ValueError('train.augment must be a mapping')
            known = {f.name for f in fields(AugmentConfig)}
            unknown = sorted(set(self.augment) - known)
            if unknown:
                raise ValueError(f'train.augment: unknown field(s) {unknown}')
            object.__setattr__(self, 'augment', AugmentConfig(**self.augment))
        object.__setattr__(self, 'categories', tuple(self.categories))
        for name in ('batch_size', 'epochs', 'log_every', 'checkpoint_every', 'heldout_size',
                     't_min', 't_max', 'stream_epoch_size'):
            check(f'train.{name}', getattr(self, name), COUNT)
        for name in ('max_steps', 'eval_every', 'match_waypoints'):
            check(f'train.{name}', getattr(self, name), _OPTIONAL_COUNT)
        for name in ('patience', 'workers', 'seed', 'stream_seed_start', 'heldout_seed_start',
                     'warmup_steps'):
            check(f'train.{name}', getattr(self, name), _INDEX)
        check('train.lr', self.lr, _LEARNING_RATE)
        check('train.lr_min', self.lr_min, _NON_NEGATIVE)
        if not self.lr_min <= self.lr < 1.0:  # numbers now; the rules checked the ranges
            raise ValueError(f'train.lr must be in (0, 1) and 0 <= lr_min <= lr, got '
                             f'lr={self.lr}, lr_min={self.lr_min}')
        if self.max_steps is not None and self.warmup_steps >= self.max_steps:
            raise ValueError(f'train.warmup_steps ({self.warmup_steps}) must be below '
                             f'train.max_steps ({self.max_steps})')
        for name in ('weight_decay', 'grad_clip', 'checkpoint_minutes'):
            check(f'train.{name}', getattr(self, name), _NON_NEGATIVE)
        check('train.s_sampling', self.s_sampling, Rule('', 'string', choices=S_SAMPLINGS))
        if self.waypoint_spacing_m is not None:
            check('train.waypoint_spacing_m', self.waypoint_spacing_m, POSITIVE)
        if not 2 <= self.t_min <= self.t_max:
            raise ValueError(f'train.t_min/t_max must satisfy 2 <= t_min <= t_max, got '
                             f'{self.t_min}, {self.t_max}')
        if self.trainable not in TRAINABLE:
            raise ValueError(f'train.trainable must be one of {TRAINABLE}, got '
                             f'{self.trainable!r}')
        if self.confidence_target not in CONFIDENCE_TARGETS:
            raise ValueError(f'train.confidence_target must be one of {CONFIDENCE_TARGETS}, '
                             f'got {self.confidence_target!r}')
        if not isinstance(self.canonical_pose, bool):
            raise ValueError(f'train.canonical_pose must be true or false, got '
                             f'{self.canonical_pose!r}')
        LossWeights(self.points_weight, self.confidence_weight, self.shape_weight)  # validates
        if not self.categories:
            raise ValueError('train.categories must not be empty')

    @classmethod
    def from_dict(cls, mapping, where='train'):
        """Return a validated config from a mapping, refusing unknown keys."""
        if mapping is None:
            mapping = {}
        if not isinstance(mapping, dict):
            raise ValueError(f'{where} must be a mapping, got {type(mapping).__name__}')
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(mapping) - known)
        if unknown:
            raise ValueError(f'{where}: unknown field(s) {unknown}; known: {sorted(known)}')
        return cls(**mapping)

    def to_dict(self):
        """Return the config as plain JSON-able values."""
        out = asdict(self)
        out['categories'] = list(self.categories)
        out['augment']['scale_range'] = list(self.augment.scale_range)
        return out

    def criterion(self):
        """Return the :class:`SetCriterion` these settings describe."""
        return SetCriterion(LossWeights(self.points_weight, self.confidence_weight,
                                        self.shape_weight),
                            gamma=self.focal_gamma, alpha=self.focal_alpha,
                            confidence_target=self.confidence_target)
