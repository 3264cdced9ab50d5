"""
The FoldPath training loop: data, steps, held-out evaluation, checkpoints, exact resume.

One process or many: under ``torchrun --nproc-per-node K`` the loop joins the process group
(gloo on CPU, nccl on GPU), wraps the model in ``DistributedDataParallel`` and splits every
global batch across ranks; without ``torchrun`` it runs in-process. Map datasets go through a
:class:`torch.utils.data.DistributedSampler` (also with one process, so the global batch of a
step is the same whatever the world size); streaming datasets shard by rank themselves.

Everything random in a step is a pure function of ``(seed, step)`` (the ``s`` values, the
augmentations, the global torch RNG the model may use) and the data order a function of
``(seed, epoch)``, so resuming from a checkpoint at step ``k`` reproduces the uninterrupted
run's losses from step ``k + 1`` on. The resumable state lives in ``RUN_DIR``:

- ``last.safetensors`` + ``last.json``: the model (``foldpath_ros.model.checkpoint``), with
  the step in its metadata;
- ``train_state.pt``: optimizer and scheduler state, step, epoch, best held-out loss, RNG
  states; a plain dict of tensors and numbers, loaded with ``torch.load(weights_only=True)``
  (no pickled code);
- ``best.safetensors`` + ``best.json``: the model with the lowest held-out loss so far;
- ``metrics.jsonl``: one JSON object per line, ``{"kind": "train" | "eval", "step": ...}``;
- ``loss_curve.png`` at the end; ``run_config.json``: the configs the run was started with.
"""
from dataclasses import asdict, dataclass, field, fields
import itertools
import json
import math
import os
from pathlib import Path
import signal
import time
import warnings
import zlib

from foldpath_ros.data.canonical import to_canonical
import numpy as np
import torch

from .augment import augment_item, AugmentConfig
from .criterion import CONFIDENCE_TARGETS, LossWeights, SetCriterion
from .matcher import hungarian_match
from .targets import build_targets, path_length

S_SAMPLINGS = ('uniform', 'equispaced', 'noisy')
# train-config fields that may change on resume without changing the results
RESUME_FREE = ('workers', 'log_every', 'checkpoint_every', 'checkpoint_minutes')
STATE_FORMAT = 'foldpath_ros.train_state/1'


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
    focal_gamma: float = 2.0
    focal_alpha: float = None
    confidence_target: str = 'binary'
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
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
                raise ValueError(f'train.{name} must be a positive integer, got {value!r}')
        for name in ('max_steps', 'eval_every', 'match_waypoints'):
            value = getattr(self, name)
            if value is not None and (not isinstance(value, int) or value <= 0):
                raise ValueError(f'train.{name} must be a positive integer or null, '
                                 f'got {value!r}')
        for name in ('patience', 'workers', 'seed', 'stream_seed_start', 'heldout_seed_start'):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f'train.{name} must be an integer >= 0, got {value!r}')
        if not (0.0 < self.lr < 1.0 and 0.0 <= self.lr_min <= self.lr):
            raise ValueError(f'train.lr must be in (0, 1) and 0 <= lr_min <= lr, got '
                             f'lr={self.lr}, lr_min={self.lr_min}')
        for name in ('weight_decay', 'grad_clip', 'checkpoint_minutes'):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f'train.{name} must be a finite number >= 0, got {value!r}')
        if self.s_sampling not in S_SAMPLINGS:
            raise ValueError(f'train.s_sampling must be one of {S_SAMPLINGS}, got '
                             f'{self.s_sampling!r}')
        if self.waypoint_spacing_m is not None and not self.waypoint_spacing_m > 0:
            raise ValueError(f'train.waypoint_spacing_m must be > 0 or null, got '
                             f'{self.waypoint_spacing_m!r}')
        if not 2 <= self.t_min <= self.t_max:
            raise ValueError(f'train.t_min/t_max must satisfy 2 <= t_min <= t_max, got '
                             f'{self.t_min}, {self.t_max}')
        if self.confidence_target not in CONFIDENCE_TARGETS:
            raise ValueError(f'train.confidence_target must be one of {CONFIDENCE_TARGETS}, '
                             f'got {self.confidence_target!r}')
        if not isinstance(self.canonical_pose, bool):
            raise ValueError(f'train.canonical_pose must be true or false, got '
                             f'{self.canonical_pose!r}')
        LossWeights(self.points_weight, self.confidence_weight)  # validates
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
        return SetCriterion(LossWeights(self.points_weight, self.confidence_weight),
                            gamma=self.focal_gamma, alpha=self.focal_alpha,
                            confidence_target=self.confidence_target)


# --------------------------------------------------------------------------- step ingredients

def step_generator(seed, step, salt=0):
    """Return a torch Generator seeded by ``(seed, step, salt)`` (a step's own randomness)."""
    mixed = np.random.SeedSequence([seed, step, salt]).generate_state(2, dtype=np.uint64)
    return torch.Generator().manual_seed(int(mixed[0] % (2 ** 63)))


def sample_s(mode, num_waypoints, generator):
    """Return ``(T,)`` relative positions in ``[-1, 1]`` drawn as ``mode`` says, ascending."""
    if mode == 'equispaced':
        return torch.linspace(-1.0, 1.0, num_waypoints)
    if mode == 'uniform':
        return torch.sort(torch.rand(num_waypoints, generator=generator) * 2.0 - 1.0).values
    if mode == 'noisy':
        base = torch.linspace(-1.0, 1.0, num_waypoints)
        half = 1.0 / max(num_waypoints - 1, 1)
        noise = (torch.rand(num_waypoints, generator=generator) * 2.0 - 1.0) * half
        return torch.sort((base + noise).clamp(-1.0, 1.0)).values
    raise ValueError(f's_sampling must be one of {S_SAMPLINGS}, got {mode!r}')


def longest_path_m(items):
    """Return the longest GT path length of a list of items, in metres."""
    longest = 0.0
    for item in items:
        for path in item['paths']:
            longest = max(longest, path_length(torch.as_tensor(path)) * float(item['scale']))
    return longest


def waypoints_for_length(length_m, config, default):
    """Return T for a batch whose longest GT path is ``length_m`` metres."""
    if config.waypoint_spacing_m is None:
        return default
    wanted = math.ceil(length_m / config.waypoint_spacing_m) + 1
    return int(min(max(wanted, config.t_min), config.t_max))


def collate(items):
    """Stack items into ``{'points': (B, P, 3), 'paths': list of lists of (K, 6) tensors}``."""
    points = torch.stack([torch.as_tensor(np.asarray(item['points']), dtype=torch.float32)
                          for item in items])  # (B, P, 3)
    paths = [[torch.as_tensor(np.asarray(path), dtype=torch.float32) for path in item['paths']]
             for item in items]
    return {'points': points, 'paths': paths}


def _identity_collate(items):
    return items


class TrainingForward(torch.nn.Module):
    """
    One training forward pass: prediction, matching and loss terms (what DDP wraps).

    With ``match_waypoints`` set, the path head first runs without gradient for all ``N``
    queries at ``match_waypoints`` of the ``T`` values of ``s``; the Hungarian matching uses
    those, and the path head then runs with gradient for the matched queries only, at all
    ``T``. The gradient equals the full computation's for the same matching (unmatched
    queries get no path loss); only the matching cost is computed on fewer samples.
    """

    def __init__(self, model, criterion, match_waypoints=None):
        """Wrap ``model`` (a FoldPath) and ``criterion`` (a SetCriterion)."""
        super().__init__()
        self.model = model
        self.criterion = criterion
        self.match_waypoints = match_waypoints

    def forward(self, points, s, targets, normalizer=None):
        """
        Return ``(LossTerms, Match)`` for ``points (B, P, 3)``, ``s (T,)`` and PathTargets.

        ``targets.paths`` is ``(B, G, T, 6)`` at the same ``s``.
        """
        steps = s.shape[-1]
        if self.match_waypoints is None or steps <= self.match_waypoints:
            poses, logits = self.model(points, s, confidence_logits=True)  # (B, N, T, 6)
            match = hungarian_match(poses[..., :3], targets.paths[..., :3], targets.mask)
            return self.criterion(poses, logits, targets, match, normalizer, logits=True), \
                match
        model = self.model
        prototypes = model.prototypes(points)  # (B, N, C)
        logits = model.confidence_head(prototypes)  # (B, N)
        picks = torch.linspace(0, steps - 1, self.match_waypoints).round().long()  # (Tm,)
        with torch.no_grad():
            coarse = model.head(prototypes, s[picks])  # (B, N, Tm, 6)
        match = hungarian_match(coarse[..., :3], targets.paths[:, :, picks, :3], targets.mask)
        batch_idx, query_idx, _ = match.batch_indices()
        count = int(batch_idx.numel())
        if count:
            selected = prototypes[batch_idx, query_idx].unsqueeze(1)  # (M, 1, C)
            matched = model.head(selected, s.expand(count, steps))[:, 0]  # (M, T, 6)
            terms = self.criterion.matched(matched, logits, targets, match, normalizer,
                                           logits=True)
        else:
            # Nothing to match on this rank: still touch the head (zero weight) so every
            # parameter takes part in the backward pass, as DDP requires.
            unused = model.head(prototypes[:1, :1], s[:2]).sum() * 0.0
            terms = self.criterion.matched(prototypes.new_zeros(0, steps, 6), logits, targets,
                                           match, normalizer, logits=True)
            terms.total = terms.total + unused
        return terms, match


# --------------------------------------------------------------------------- data sources

class MapData:
    """A map-style dataset fed through a (distributed) sampler, reshuffled each epoch."""

    def __init__(self, dataset, config, rank, world):
        """Wrap ``dataset`` (``__len__`` + ``__getitem__`` returning item dicts)."""
        self.dataset = dataset
        self.config = config
        self.rank, self.world = rank, world
        self.local_batch = config.batch_size // world
        self.steps_per_epoch = len(dataset) // config.batch_size
        if self.steps_per_epoch == 0:
            raise ValueError(f'the training set has {len(dataset)} samples, fewer than one '
                             f'batch of {config.batch_size}')

    def batches(self, epoch, skip):
        """Yield the local item lists of ``epoch``, skipping its first ``skip`` steps."""
        from torch.utils.data import DataLoader, DistributedSampler

        sampler = DistributedSampler(self.dataset, num_replicas=self.world, rank=self.rank,
                                     shuffle=True, seed=self.config.seed, drop_last=True)
        sampler.set_epoch(epoch)
        if hasattr(self.dataset, 'set_epoch'):  # e.g. PaintNetDataset re-drawing its clouds
            self.dataset.set_epoch(epoch)
        indices = list(sampler)[:self.steps_per_epoch * self.local_batch]
        indices = indices[skip * self.local_batch:]
        loader = DataLoader(self.dataset, batch_size=self.local_batch, sampler=indices,
                            collate_fn=_identity_collate, num_workers=self.config.workers,
                            drop_last=True, persistent_workers=False)
        yield from loader


class StreamWindow(torch.utils.data.IterableDataset):
    """
    Items ``start .. start + count - 1`` of a ``StreamingParts`` stream, sharded.

    Stream index ``i`` goes to shard ``i % S`` (``S = world * num_workers``, shard
    ``rank * num_workers + worker``), the sharding ``StreamingParts`` itself uses; a
    ``DataLoader`` with ``batch_size=None`` returns each rank's items in stream order, so the
    union of the ranks' ``k``-th local batches is global batch ``k`` whatever the world size.
    Starting at any ``start`` is what makes resuming mid-epoch exact.
    """

    def __init__(self, stream, start, count, rank, world):
        """Wrap ``stream`` (anything with ``item(index)``)."""
        super().__init__()
        self.stream, self.start, self.count = stream, int(start), int(count)
        self.rank, self.world = rank, world

    def __iter__(self):
        """Yield this shard's items in stream order."""
        info = torch.utils.data.get_worker_info()
        workers, worker = (1, 0) if info is None else (info.num_workers, info.id)
        shards = self.world * workers
        for index in range(self.rank * workers + worker, self.count, shards):
            yield self.stream.item(self.start + index)


class StreamData:
    """The streaming procedural dataset: a fresh part every sample, sharded by rank."""

    def __init__(self, stream, config, rank, world):
        """Feed from ``stream`` (``foldpath_ros.data.streaming.StreamingParts``)."""
        self.stream = stream
        self.config = config
        self.rank, self.world = rank, world
        self.local_batch = config.batch_size // world
        self.steps_per_epoch = config.stream_epoch_size // config.batch_size
        if self.steps_per_epoch == 0:
            raise ValueError('train.stream_epoch_size must be at least one batch')

    def batches(self, epoch, skip):
        """Yield the local item lists of ``epoch`` (parts never repeat across epochs)."""
        from torch.utils.data import DataLoader

        per_epoch = self.steps_per_epoch * self.config.batch_size
        start = epoch * per_epoch + skip * self.config.batch_size
        count = (self.steps_per_epoch - skip) * self.config.batch_size
        window = StreamWindow(self.stream, start, count, self.rank, self.world)
        loader = DataLoader(window, batch_size=None, collate_fn=_identity_collate,
                            num_workers=self.config.workers,
                            prefetch_factor=4 * self.local_batch if self.config.workers else None)
        items = iter(loader)
        while True:
            batch = list(itertools.islice(items, self.local_batch))
            if len(batch) < self.local_batch:
                return
            yield batch


# --------------------------------------------------------------------------- distributed

@dataclass
class Distributed:
    """Process-group facts of this process (world 1 without torchrun)."""

    rank: int = 0
    world: int = 1
    device: str = 'cpu'
    initialised_here: bool = False

    @property
    def is_main(self):
        """Return True on the rank that logs, evaluates and checkpoints."""
        return self.rank == 0


def init_distributed(device='auto'):
    """Join the torchrun process group if ``WORLD_SIZE`` > 1; return :class:`Distributed`."""
    import torch.distributed as dist

    world = int(os.environ.get('WORLD_SIZE', '1'))
    if device == 'auto':
        device = 'cuda' if torch.cuda.is_available() else 'cpu'
    if world <= 1:
        return Distributed(device=device)
    rank = int(os.environ['RANK'])
    if device.startswith('cuda'):
        local = int(os.environ.get('LOCAL_RANK', '0'))
        torch.cuda.set_device(local)
        device = f'cuda:{local}'
    if not dist.is_initialized():
        dist.init_process_group(backend='nccl' if device.startswith('cuda') else 'gloo')
        return Distributed(rank, world, device, initialised_here=True)
    return Distributed(rank, world, device)


def _all_reduce(values, op, dist_info):
    """All-reduce a list of floats across ranks (identity on one process)."""
    if dist_info.world == 1:
        return list(values)
    import torch.distributed as dist

    tensor = torch.tensor(values, dtype=torch.float64,
                          device=dist_info.device if dist_info.device.startswith('cuda')
                          else 'cpu')
    dist.all_reduce(tensor, op=op)
    return tensor.cpu().tolist()


# --------------------------------------------------------------------------- the trainer

class Trainer:
    """
    Train a FoldPath model; see the module docstring for the run folder layout.

    Parameters
    ----------
    model_config
        ``foldpath_ros.model.config.FoldPathConfig``.
    config
        :class:`TrainConfig`.
    out_dir
        run folder (created).
    train_data
        :class:`MapData` or :class:`StreamData`.
    heldout_items
        list of item dicts, the fixed held-out set (evaluated on rank 0).
    normalization_scale
        dataset scale factor in metres (stored in checkpoints).
    categories
        categories the model is trained on (stored in checkpoints).
    dist_info
        :class:`Distributed`.
    resume
        continue from ``out_dir``'s last checkpoint.
    max_minutes
        stop (with a checkpoint) after this many minutes of this invocation.
    progress
        show a tqdm progress bar on rank 0.

    """

    def __init__(self, model_config, config, out_dir, train_data, heldout_items,
                 normalization_scale, categories, dist_info=None, resume=False,
                 max_minutes=None, progress=True, data_spec=None, stop_at_step=None,
                 init_from=None):
        """
        Build model, optimizer, schedule; restore the state when resuming.

        ``init_from`` (a checkpoint of the same architecture and normalisation scale) starts a
        new run from its weights, with a fresh optimizer and schedule (a warm start; a resumed
        run ignores it: its weights are in its own state).
        """
        from foldpath_ros.model.foldpath import FoldPath

        self.model_config = model_config
        self.config = config
        self.out_dir = Path(out_dir)
        self.train_data = train_data
        self.heldout_items = [to_canonical(item) if config.canonical_pose else item
                              for item in heldout_items]
        self.normalization_scale = float(normalization_scale)
        self.categories = list(categories)
        self.dist = dist_info or Distributed()
        self.max_minutes = max_minutes
        self.progress = progress and self.dist.is_main
        self.data_spec = data_spec
        self.stop_at_step = stop_at_step
        if config.batch_size % self.dist.world:
            raise ValueError(f'train.batch_size ({config.batch_size}) must be divisible by the '
                             f'number of processes ({self.dist.world})')
        self.steps_per_epoch = train_data.steps_per_epoch
        self.total_steps = config.max_steps or config.epochs * self.steps_per_epoch
        self.eval_every = config.eval_every or self.steps_per_epoch
        self.criterion = config.criterion()

        torch.manual_seed(config.seed)  # identical initial weights on every rank
        self.model = FoldPath(model_config).to(self.dist.device)
        self.init_from = None
        if init_from is not None and not resume:
            self._warm_start(init_from)
        # fused Adam: one kernel over all parameters; the per-tensor default costs more than
        # the whole backward pass of the small model on a CPU.
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=config.lr,
                                          weight_decay=config.weight_decay, fused=True)
        self.scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(
            self.optimizer, T_max=max(self.total_steps, 1), eta_min=config.lr_min)
        self.step = 0
        self.best_heldout = math.inf
        self.evals_since_best = 0
        self.samples_seen = 0
        self.skipped_steps = 0
        self.out_dir.mkdir(parents=True, exist_ok=True)
        if resume:
            self._restore()
        elif self.dist.is_main:
            if (self.out_dir / 'train_state.pt').exists():
                raise ValueError(f'{self.out_dir} already holds a run (train_state.pt); pass '
                                 '--resume to continue it or choose another --out')
            self._write_run_config()
            (self.out_dir / 'metrics.jsonl').write_text('')
        self.net = TrainingForward(self.model, self.criterion, config.match_waypoints)
        if self.dist.world > 1:
            from torch.nn.parallel import DistributedDataParallel

            self.net = DistributedDataParallel(
                self.net, device_ids=None if self.dist.device == 'cpu' else [self.dist.device])

    def _warm_start(self, path):
        """Load the weights of checkpoint ``path``; refuse another architecture or scale."""
        from foldpath_ros.model.checkpoint import load_checkpoint
        from foldpath_ros.model.config import model_config_to_dict

        loaded = load_checkpoint(path)
        ours, theirs = model_config_to_dict(self.model_config), model_config_to_dict(
            loaded.config)
        if ours != theirs:
            differ = sorted(key for key in set(ours) | set(theirs)
                            if ours.get(key) != theirs.get(key))
            raise ValueError(f'--init {path}: its architecture differs from this run in '
                             f'{", ".join(differ)}')
        if not math.isclose(loaded.normalization_scale, self.normalization_scale,
                            rel_tol=1e-9):
            raise ValueError(f'--init {path}: normalization_scale {loaded.normalization_scale} '
                             f'differs from this run, {self.normalization_scale} (the weights are '
                             'tied to it)')
        self.model.load_state_dict(loaded.model.state_dict())
        self.init_from = {'path': str(path),
                          'samples_seen': loaded.metadata.get('samples_seen'),
                          'step': loaded.metadata.get('step')}

    # ------------------------------------------------------------------ run folder

    def _write_run_config(self):
        from foldpath_ros.model.config import model_config_to_dict

        document = {'model': model_config_to_dict(self.model_config),
                    'train': self.config.to_dict(),
                    'normalization_scale': self.normalization_scale,
                    'categories': self.categories, 'world_size': self.dist.world,
                    'data': self.data_spec, 'init_from': self.init_from}
        (self.out_dir / 'run_config.json').write_text(json.dumps(document, indent=2) + '\n')

    def _log(self, record):
        if not self.dist.is_main:
            return
        with open(self.out_dir / 'metrics.jsonl', 'a') as stream:
            stream.write(json.dumps(record) + '\n')

    def _save_model(self, stem, extra=None):
        from foldpath_ros.model.checkpoint import save_checkpoint

        metadata = {'step': self.step, 'epoch': self.step // self.steps_per_epoch,
                    'samples_seen': self.samples_seen, 'train_config': self.config.to_dict()}
        if self.init_from is not None:
            metadata['init_from'] = self.init_from
        metadata.update(extra or {})
        save_checkpoint(self.out_dir / stem, self.model,
                        normalization_scale=self.normalization_scale,
                        categories=self.categories, metadata=metadata)

    def save_state(self):
        """Write ``last.*`` (model) and ``train_state.pt`` (everything else) atomically-ish."""
        if not self.dist.is_main:
            return
        self._save_model('last')
        state = {
            'format': STATE_FORMAT,
            'step': self.step,
            'samples_seen': self.samples_seen,
            'skipped_steps': self.skipped_steps,
            'best_heldout': self.best_heldout,
            'evals_since_best': self.evals_since_best,
            'optimizer': self.optimizer.state_dict(),
            'scheduler': self.scheduler.state_dict(),
            'torch_rng': torch.get_rng_state(),
            'world_size': self.dist.world,
        }
        tmp = self.out_dir / 'train_state.pt.tmp'
        torch.save(state, tmp)
        os.replace(tmp, self.out_dir / 'train_state.pt')
        self._last_save_time = time.monotonic()

    def _restore(self):
        from safetensors.torch import load_file

        state_path = self.out_dir / 'train_state.pt'
        model_path = self.out_dir / 'last.safetensors'
        meta_path = self.out_dir / 'last.json'
        for path in (state_path, model_path, meta_path):
            if not path.exists():
                raise FileNotFoundError(f'--resume: {path} not found (no checkpoint to resume)')
        try:
            state = torch.load(state_path, map_location='cpu', weights_only=True)
        except Exception as error:  # noqa: B902 - torch raises many types for a bad file
            raise ValueError(f'{state_path}: not a readable training state: {error}') from None
        if not isinstance(state, dict) or state.get('format') != STATE_FORMAT:
            raise ValueError(f'{state_path}: not a {STATE_FORMAT} file')
        run_config = json.loads((self.out_dir / 'run_config.json').read_text())
        self.init_from = run_config.get('init_from')
        stored = run_config.get('train', {})
        changed = sorted(k for k, v in self.config.to_dict().items()
                         if k not in RESUME_FREE and stored.get(k) != v)
        if changed:
            raise ValueError(f'--resume: training config differs from {self.out_dir}/'
                             f'run_config.json in {changed}; resume with the same settings')
        meta = json.loads(meta_path.read_text())
        model_step = _find_step(meta)
        if model_step is not None and model_step != state['step']:
            raise ValueError(f'--resume: {model_path} is from step {model_step} but '
                             f'{state_path} from step {state["step"]} (interrupted while '
                             'saving); cannot resume exactly')
        weights = load_file(str(model_path), device='cpu')
        missing, unexpected = self.model.load_state_dict(weights, strict=False)
        if missing or unexpected:
            raise ValueError(f'--resume: {model_path} does not fit the model (missing '
                             f'{missing[:3]}, unexpected {unexpected[:3]})')
        self.optimizer.load_state_dict(state['optimizer'])
        self.scheduler.load_state_dict(state['scheduler'])
        torch.set_rng_state(state['torch_rng'])
        self.step = int(state['step'])
        self.samples_seen = int(state['samples_seen'])
        self.skipped_steps = int(state.get('skipped_steps', 0))
        self.best_heldout = float(state['best_heldout'])
        self.evals_since_best = int(state['evals_since_best'])
        if self.dist.is_main:
            # Drop log lines written after the checkpoint (they will be recomputed).
            metrics = self.out_dir / 'metrics.jsonl'
            kept = [line for line in metrics.read_text().splitlines()
                    if line.strip() and json.loads(line).get('step', 0) <= self.step]
            metrics.write_text(''.join(line + '\n' for line in kept))

    # ------------------------------------------------------------------ one step

    def _prepare(self, items, step, augment):
        """Return local ``items`` at ``step``, augmented when ``augment``."""
        if augment and self.config.augment.enabled:
            # Seeded by the part's name, not its slot in this rank's batch, so the same global
            # batch is augmented alike whatever the number of processes.
            items = [augment_item(item, self.config.augment,
                                  np.random.default_rng([self.config.seed, step,
                                                         zlib.crc32(str(item['name']).encode())]))
                     for item in items]
        if self.config.canonical_pose:
            items = [to_canonical(item) for item in items]
        return items

    def _losses(self, items, s, normalizer=None):
        batch = collate(items)
        points = batch['points'].to(self.dist.device)  # (B, P, 3)
        poses, logits = self.model(points, s.to(self.dist.device),
                                   confidence_logits=True)  # (B, N, T, 6), (B, N)
        targets = build_targets(batch['paths'], s)
        targets.paths = targets.paths.to(self.dist.device)  # (B, G, T, 6)
        match = hungarian_match(poses[..., :3], targets.paths[..., :3], targets.mask)
        terms = self.criterion(poses, logits, targets, match, normalizer, logits=True)
        return terms, poses, logits.detach().sigmoid(), targets, match

    def _forward_backward(self, items, s, normalizer):
        """
        Accumulate the gradient of the batch loss on ``items``; return its terms as floats.

        The loss is a sum over samples divided by ``normalizer`` (matching is per sample), so
        on one process it is computed over contiguous shares of the batch, one per torch
        thread, each on its own Python thread running single-threaded (:func:`split_threads`):
        the shares' gradients add up in the parameters' ``.grad`` (two shares: ``a + b``,
        the same bits in either order) and their terms add up to the batch's. On 2 CPU cores
        this beats one 2-thread pass, whose many mid-sized ops pay an OpenMP fork/join each.
        """
        from foldpath_ros.model.threads import split_threads

        device = self.dist.device
        shares = {}

        def run(start, stop):
            batch = collate(items[start:stop])
            targets = build_targets(batch['paths'], s)
            targets.paths = targets.paths.to(device)  # (b, G, T, 6)
            terms, _ = self.net(batch['points'].to(device), s.to(device), targets, normalizer)
            terms.total.backward()
            shares[start] = terms.as_floats()

        if self.dist.world == 1:
            split_threads(run, len(items), torch.device(device))
        else:
            run(0, len(items))
        return {key: sum(share[key] for _, share in sorted(shares.items()))
                for key in shares[0]}

    def train_step(self, items):
        """Run one optimizer step on this rank's ``items``; return the logged terms dict."""
        step = self.step + 1
        items = self._prepare(items, step, augment=True)
        torch.manual_seed(int(step_generator(self.config.seed, step, 1).initial_seed()))
        local_count = float(sum(len(item['paths']) for item in items))
        length, stop = _all_reduce([longest_path_m(items), float(self._stop_requested())],
                                   _max_op(), self.dist)
        self._stop_flag = stop > 0
        num_waypoints = waypoints_for_length(length, self.config,
                                             self.model_config.train_waypoints)
        s = sample_s(self.config.s_sampling, num_waypoints,
                     step_generator(self.config.seed, step))
        self.net.train()
        # Global count of GT paths (an upper bound on matched pairs, equal when G <= N):
        # dividing by it / world makes DDP's averaged gradient the global-batch gradient.
        (global_count,) = _all_reduce([local_count], _sum_op(), self.dist)
        normalizer = max(global_count, 1.0) / self.dist.world
        self.optimizer.zero_grad(set_to_none=True)
        record = self._forward_backward(items, s, normalizer)
        max_norm = self.config.grad_clip if self.config.grad_clip > 0 else math.inf
        grad_norm = float(torch.nn.utils.clip_grad_norm_(self.model.parameters(), max_norm,
                                                         foreach=True))
        # A non-finite gradient (identical on every rank after DDP's all-reduce) would turn the
        # weights into NaN for good, and an exact resume would replay it: skip that update.
        skipped = not math.isfinite(grad_norm)
        if skipped:
            self.optimizer.zero_grad(set_to_none=True)
            self.skipped_steps += 1
        else:
            self.optimizer.step()
        with warnings.catch_warnings():  # the schedule advances on a skipped step too
            warnings.filterwarnings('ignore', message='Detected call of `lr_scheduler.step')
            self.scheduler.step()
        self.step = step
        self.samples_seen += self.config.batch_size
        if self.dist.world > 1:
            keys = sorted(record)
            summed = _all_reduce([record[k] for k in keys], _sum_op(), self.dist)
            # Each rank's terms are its share of the global sum times the world size.
            record = {k: v / self.dist.world for k, v in zip(keys, summed)}
        record.update(T=num_waypoints, lr=self.scheduler.get_last_lr()[0],
                      grad_norm=grad_norm if not skipped else None,
                      skipped_steps=self.skipped_steps)
        return record

    # ------------------------------------------------------------------ held-out evaluation

    @torch.no_grad()
    def evaluate(self, batch_size=None):
        """
        Return held-out loss terms and F-score proxies (equispaced ``s``, no augmentation).

        ``fproxy``: mean over GT paths of the index-aligned point-wise F-score of its matched
        prediction (fraction of samples within 0.025 normalised units and 10°; 0 if
        unmatched). ``recall50``: fraction of GT paths whose matched prediction has
        ``fproxy >= 0.5`` and confidence >= 0.5; ``precision50``: fraction of predictions
        with confidence >= 0.5 that are such a match.
        """
        if not self.heldout_items:
            return {}
        batch_size = batch_size or self.config.batch_size
        self.model.eval()
        sums = {}
        matched_total, gt_total, good_total, conf_total, f_total = 0, 0, 0, 0, 0.0
        cos_limit = math.cos(math.radians(10.0))
        for start in range(0, len(self.heldout_items), batch_size):
            items = self.heldout_items[start:start + batch_size]
            num_waypoints = waypoints_for_length(longest_path_m(items), self.config,
                                                 self.model_config.train_waypoints)
            s = torch.linspace(-1.0, 1.0, num_waypoints)
            terms, poses, confidences, targets, match = self._losses(items, s)
            weight = max(terms.num_matched, 1)  # undo the per-batch normalisation
            matched_total += weight
            for key, value in terms.as_floats().items():
                sums[key] = sums.get(key, 0.0) + value * weight
            batch_idx, query_idx, target_idx = match.batch_indices()
            pred = poses[batch_idx, query_idx]  # (M, T, 6)
            gt = targets.paths[batch_idx, target_idx]  # (M, T, 6)
            close = torch.linalg.vector_norm(pred[..., :3] - gt[..., :3], dim=-1) < 0.025
            aligned = torch.nn.functional.cosine_similarity(pred[..., 3:], gt[..., 3:],
                                                            dim=-1) > cos_limit
            fscore = (close & aligned).float().mean(dim=-1)  # (M,)
            confident = confidences[batch_idx, query_idx] >= 0.5
            gt_total += int(targets.mask.sum())
            f_total += float(fscore.sum())
            good_total += int(((fscore >= 0.5) & confident).sum())
            conf_total += int((confidences >= 0.5).sum())
        out = {key: value / matched_total for key, value in sums.items()}
        out.update(fproxy=f_total / max(gt_total, 1), recall50=good_total / max(gt_total, 1),
                   precision50=good_total / max(conf_total, 1))
        return out

    # ------------------------------------------------------------------ the run

    def _stop_requested(self):
        if getattr(self, '_signal_stop', False):
            return True
        if self.stop_at_step is not None and self.step + 1 >= self.stop_at_step:
            return True
        if self.max_minutes is not None and \
                time.monotonic() - self._start_time > self.max_minutes * 60.0:
            return True
        return False

    def run(self):
        """
        Train until the step budget, early stopping, ``max_minutes`` or a signal.

        Returns a summary dict (``step``, ``reason``, ``best_heldout``, ``samples_per_s``).
        """
        self._start_time = time.monotonic()
        self._last_save_time = self._start_time
        self._stop_flag = False
        previous = {}
        if self.dist.is_main:
            for sig in (signal.SIGTERM, signal.SIGINT):
                previous[sig] = signal.signal(sig, self._on_signal)
        bar = None
        if self.progress:
            from tqdm import tqdm

            bar = tqdm(total=self.total_steps, initial=self.step, unit='step',
                       dynamic_ncols=True, mininterval=1.0, smoothing=0.05)
        reason = 'done'
        window_start, window_samples = time.monotonic(), 0
        samples_per_s = 0.0
        try:
            while self.step < self.total_steps:
                epoch, skip = divmod(self.step, self.steps_per_epoch)
                for items in self.train_data.batches(epoch, skip):
                    record = self.train_step(items)
                    window_samples += self.config.batch_size
                    elapsed = time.monotonic() - window_start
                    if self.step % self.config.log_every == 0 or self.step == self.total_steps:
                        samples_per_s = window_samples / max(elapsed, 1e-9)
                        window_start, window_samples = time.monotonic(), 0
                        self._log({'kind': 'train', 'step': self.step, 'epoch': epoch,
                                   'samples_seen': self.samples_seen,
                                   'samples_per_s': samples_per_s, **record})
                    if bar is not None:
                        bar.update(1)
                        bar.set_postfix(loss=f'{record["loss"]:.3f}',
                                        pos=f'{record["position"]:.3f}',
                                        ori=f'{record["orientation"]:.3f}',
                                        conf=f'{record["conf"]:.3f}', T=record['T'],
                                        sps=f'{samples_per_s:.1f}', refresh=False)
                    if self.step % self.eval_every == 0 or self.step == self.total_steps:
                        if self._evaluate_and_track(epoch):
                            reason = 'early_stop'
                    if self._stop_flag and reason == 'done':
                        reason = 'signal' if getattr(self, '_signal_stop', False) \
                            else 'stop_at_step' if self.stop_at_step is not None \
                            and self.step >= self.stop_at_step else 'max_minutes'
                    due = self.step % self.config.checkpoint_every == 0 or (
                        self.config.checkpoint_minutes > 0 and time.monotonic()
                        - self._last_save_time > self.config.checkpoint_minutes * 60.0)
                    if reason != 'done' or due or self.step == self.total_steps:
                        self.save_state()
                    if reason != 'done' or self.step >= self.total_steps:
                        break
                if reason != 'done':
                    break
        finally:
            if bar is not None:
                bar.close()
            for sig, handler in previous.items():
                signal.signal(sig, handler)
        if self.dist.is_main and reason in ('done', 'early_stop'):
            plot_loss_curve(self.out_dir / 'metrics.jsonl', self.out_dir / 'loss_curve.png')
        return {'step': self.step, 'reason': reason, 'best_heldout': self.best_heldout,
                'samples_per_s': samples_per_s}

    def _evaluate_and_track(self, epoch):
        """Evaluate on rank 0, keep ``best.*``; return True when early stopping triggers."""
        stop = 0.0
        if self.dist.is_main and self.heldout_items:
            started = time.monotonic()
            result = self.evaluate()
            self._log({'kind': 'eval', 'step': self.step, 'epoch': epoch,
                       'seconds': time.monotonic() - started, **result})
            if result['loss'] < self.best_heldout:
                self.best_heldout = result['loss']
                self.evals_since_best = 0
                self._save_model('best', {'heldout': result})
            else:
                self.evals_since_best += 1
            if self.config.patience and self.evals_since_best >= self.config.patience:
                stop = 1.0
        (stop,) = _all_reduce([stop], _max_op(), self.dist)
        return stop > 0

    def _on_signal(self, signum, frame):
        self._signal_stop = True


def _find_step(meta):
    """Return the training step stored in a checkpoint JSON's metadata, if any."""
    if not isinstance(meta, dict):
        return None
    if isinstance(meta.get('metadata'), dict) and 'step' in meta['metadata']:
        return int(meta['metadata']['step'])
    for value in meta.values():
        if isinstance(value, dict) and 'step' in value and 'train_config' in value:
            return int(value['step'])
    return None


def _max_op():
    import torch.distributed as dist

    return dist.ReduceOp.MAX


def _sum_op():
    import torch.distributed as dist

    return dist.ReduceOp.SUM


def read_metrics(path):
    """Return the records of a ``metrics.jsonl`` file as a list of dicts."""
    records = []
    for number, line in enumerate(Path(path).read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError as error:
            raise ValueError(f'{path}:{number}: not JSON: {error}') from None
    return records


def plot_loss_curve(metrics_path, png_path):
    """Plot train and held-out loss terms against the step from ``metrics.jsonl`` into a PNG."""
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    records = read_metrics(metrics_path)
    train = [r for r in records if r.get('kind') == 'train']
    heldout = [r for r in records if r.get('kind') == 'eval']
    figure, axes = plt.subplots(1, 2, figsize=(11, 4))
    for key, colour in (('loss', 'k'), ('position', 'tab:blue'), ('orientation', 'tab:green'),
                        ('conf', 'tab:red')):
        if train:
            axes[0].plot([r['step'] for r in train], [r[key] for r in train], colour,
                         alpha=0.5, label=f'train {key}')
        if heldout:
            axes[0].plot([r['step'] for r in heldout], [r[key] for r in heldout], colour,
                         linestyle='--', marker='o', markersize=3, label=f'held-out {key}')
    axes[0].set_yscale('log')
    axes[0].set_xlabel('step')
    axes[0].set_ylabel('loss (normalised units)')
    axes[0].legend(fontsize=7)
    if heldout:
        for key in ('fproxy', 'recall50', 'precision50'):
            axes[1].plot([r['step'] for r in heldout], [r.get(key, 0.0) for r in heldout],
                         marker='o', markersize=3, label=f'held-out {key}')
        axes[1].set_ylim(0.0, 1.0)
        axes[1].legend(fontsize=7)
    axes[1].set_xlabel('step')
    figure.tight_layout()
    figure.savefig(png_path, dpi=100)
    plt.close(figure)
