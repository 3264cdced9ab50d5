"""
The FoldPath trainer: steps, held-out evaluation, checkpoints, exact resume.

One process or many: under ``torchrun --nproc-per-node K`` the trainer joins the process group
(gloo on CPU, nccl on GPU, :mod:`.distributed`), wraps the step's loss in
``DistributedDataParallel`` and splits every global batch across ranks; without ``torchrun`` it
runs in-process. The batches come from :mod:`.sources`, the settings from :mod:`.config`; the
forward pass is the model's own :meth:`~foldpath_ros.model.foldpath.FoldPath.training_forward`.

Everything random in a step is a pure function of ``(seed, step)`` (the ``s`` values, the
augmentations, the global torch RNG the model may use) and the data order a function of
``(seed, epoch)``, so resuming from a checkpoint at step ``k`` reproduces the uninterrupted
run's losses from step ``k + 1`` on. The resumable state lives in ``RUN_DIR``
(:mod:`.run_folder`).
"""
import math
from pathlib import Path
import signal
import time
import warnings
import zlib

from foldpath_ros.data.canonical import to_canonical
from foldpath_ros.metrics.ap_dtw import DELTA, THETA_DEG
import numpy as np
import torch

from . import run_folder
from .augment import augment_item
from .criterion import shape_quality, TrainingLoss
from .curves import plot_loss_curve
from .distributed import all_reduce, Distributed, max_op, sum_op
from .sources import collate
from .targets import build_targets
from .waypoints import longest_path_m, sample_s, waypoints_for_length


def step_generator(seed, step, salt=0):
    """Return a torch Generator seeded by ``(seed, step, salt)`` (a step's own randomness)."""
    mixed = np.random.SeedSequence([seed, step, salt]).generate_state(2, dtype=np.uint64)
    return torch.Generator().manual_seed(int(mixed[0] % (2 ** 63)))


# The decoder's learned queries: the one weight whose shape follows model.num_queries.
QUERIES = 'decoder.queries'
# Spread of a grown query around the trained query it copies, relative to the queries' std.
QUERY_COPY_NOISE = 0.1
#: Model fields a warm start may change: no weight's shape depends on the cloud's size, and
#: the learned queries are resized.
WARM_START_FREE = ('num_points', 'num_queries')


def resized_queries(queries, count, seed):
    """
    Return trained queries ``(N, C)`` resized to ``(count, C)`` for a warm start.

    The ``N`` trained queries are kept (``count`` below ``N`` is refused: a fine-tune that
    dropped trained queries would lose strokes silently); each added query ``N + k`` is a copy
    of query ``k mod N`` plus Gaussian noise of :data:`QUERY_COPY_NOISE` times the queries' std
    (seeded by ``seed``), so that it starts where a trained query predicts a stroke and the
    noise breaks the tie between identical outputs. Measured on shelves (issue 12, ninth
    session): 3,000 steps at 5e-5 did not drive copies and originals apart, and the 48-query
    model predicted duplicates.
    """
    queries = queries.detach()
    if count < len(queries):
        raise ValueError(f'--init: the checkpoint has {len(queries)} queries, this run '
                         f'{count}; a warm start may add queries, not drop trained ones')
    source = queries[torch.arange(count - len(queries)) % len(queries)]
    noise = torch.randn(source.shape, generator=torch.Generator().manual_seed(int(seed)),
                        dtype=queries.dtype).to(queries.device)
    return torch.cat([queries, source + QUERY_COPY_NOISE * queries.std() * noise])


# --------------------------------------------------------------------------- the trainer

class _WarmupCosine:
    """LambdaLR factor: linear warm-up to 1 over ``warmup`` steps, then a cosine to ``floor``."""

    def __init__(self, warmup, total, floor):
        self.warmup, self.total, self.floor = warmup, total, floor

    def __call__(self, step):
        if step < self.warmup:
            return (step + 1) / self.warmup
        progress = min((step - self.warmup) / max(self.total - self.warmup, 1), 1.0)
        return self.floor + (1.0 - self.floor) * 0.5 * (1.0 + math.cos(math.pi * progress))


def learning_rate_schedule(optimizer, config, total_steps):
    """
    Return the run's schedule: ``train.warmup_steps`` of linear warm-up, then a cosine.

    Without warm-up it is torch's CosineAnnealingLR, as every run before the warm-up existed
    used, so their saved schedules resume unchanged.
    """
    if not config.warmup_steps:
        return torch.optim.lr_scheduler.CosineAnnealingLR(
            optimizer, T_max=max(total_steps, 1), eta_min=config.lr_min)
    factor = _WarmupCosine(config.warmup_steps, total_steps, config.lr_min / config.lr)
    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)


class Trainer:
    """
    Train a FoldPath model; see :mod:`.run_folder` for what it writes to ``out_dir``.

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
                 init_from=None, init_optimizer=None):
        """
        Build model, optimizer, schedule; restore the state when resuming.

        ``init_from`` (a checkpoint of the same architecture and normalisation scale) starts a
        new run from its weights, with a fresh optimizer and schedule (a warm start; a resumed
        run ignores it: its weights are in its own state). Its ``num_queries`` may differ:
        the learned queries are resized (:func:`resized_queries`). ``init_optimizer`` (a run
        folder, with ``init_from``) also starts Adam from that run's moment estimates
        (:meth:`_warm_optimizer`); the schedule is still this run's, from its step 0.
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
        if config.trainable != 'all':
            if init_from is None and not resume:
                raise ValueError(f'train.trainable {config.trainable!r} trains one part of a '
                                 'trained model: give --init CHECKPOINT')
            self.model.requires_grad_(False)
            getattr(self.model, config.trainable).requires_grad_(True)
        trainable = [p for p in self.model.parameters() if p.requires_grad]
        # fused Adam: one kernel over all parameters; the per-tensor default costs more than
        # the whole backward pass of the small model on a CPU.
        self.optimizer = torch.optim.Adam(trainable, lr=config.lr,
                                          weight_decay=config.weight_decay, fused=True)
        self.scheduler = learning_rate_schedule(self.optimizer, config, self.total_steps)
        if init_optimizer is not None and not resume:
            if init_from is None:
                raise ValueError('init_optimizer (--init-optimizer) seeds the moments of a warm '
                                 'start: give init_from (--init CHECKPOINT) too')
            self._warm_optimizer(init_optimizer)
        self.step = 0
        self.best_heldout = math.inf
        self.evals_since_best = 0
        self.samples_seen = 0
        self.skipped_steps = 0
        self.out_dir.mkdir(parents=True, exist_ok=True)
        if resume:
            self._restore()
        elif self.dist.is_main:
            run_folder.start_run_folder(self.out_dir, self._run_config())
        # The step's loss (head with gradient for matched queries only) is what DDP wraps; the
        # held-out evaluation runs the same forward with the head for every query at all T.
        self.net = TrainingLoss(self.model, self.criterion, config.match_waypoints)
        self.heldout_loss = TrainingLoss(self.model, self.criterion)
        if self.dist.world > 1:
            from torch.nn.parallel import DistributedDataParallel

            self.net = DistributedDataParallel(
                self.net, device_ids=None if self.dist.device == 'cpu' else [self.dist.device])

    def _load_weights(self, path, what, same_scale, warm_start=False):
        """
        Load checkpoint ``path`` into ``self.model``; return its LoadedCheckpoint.

        One loader for warm starts and resumes: ``foldpath_ros.model.checkpoint``'s (strict
        weights, shapes and dtypes checked). Another architecture is refused, naming the
        fields that differ, and so is another normalisation scale when ``same_scale``;
        ``what`` starts the error messages. A ``warm_start`` may differ in
        :data:`WARM_START_FREE`: ``num_points`` (no weight depends on the cloud's size) and
        ``num_queries`` (the learned queries resized by :func:`resized_queries`).
        """
        from foldpath_ros.model.checkpoint import load_checkpoint
        from foldpath_ros.model.config import model_config_to_dict

        loaded = load_checkpoint(path)
        ours, theirs = model_config_to_dict(self.model_config), model_config_to_dict(
            loaded.config)
        differ = sorted(key for key in set(ours) | set(theirs)
                        if ours.get(key) != theirs.get(key))
        if set(differ) - set(WARM_START_FREE if warm_start else ()):
            raise ValueError(f'{what}: its architecture differs from this run in '
                             f'{", ".join(differ)}')
        if same_scale and not math.isclose(loaded.normalization_scale,
                                           self.normalization_scale, rel_tol=1e-9):
            raise ValueError(f'{what}: normalization_scale {loaded.normalization_scale} '
                             f'differs from this run, {self.normalization_scale} (the weights are '
                             'tied to it)')
        state = loaded.model.state_dict()
        if 'num_queries' in differ:
            state[QUERIES] = resized_queries(state[QUERIES], self.model_config.num_queries,
                                             self.config.seed)
        self.model.load_state_dict(state)
        return loaded

    def _warm_start(self, path):
        """Start from the weights of checkpoint ``path`` (same architecture and scale)."""
        loaded = self._load_weights(path, f'--init {path}', same_scale=True, warm_start=True)
        self.init_from = {'path': str(path),
                          'samples_seen': loaded.metadata.get('samples_seen'),
                          'step': loaded.metadata.get('step')}
        if loaded.config.num_points != self.model_config.num_points:
            self.init_from['num_points'] = loaded.config.num_points
        if loaded.config.num_queries != self.model_config.num_queries:
            self.init_from['num_queries'] = loaded.config.num_queries
            if self.dist.is_main:
                print(f'train: --init {path} has {loaded.config.num_queries} queries, this run '
                      f'{self.model_config.num_queries}: the trained ones are kept, the others '
                      'start as noisy copies', flush=True)

    def _warm_optimizer(self, run_dir):
        """
        Start Adam from the moment estimates in run folder ``run_dir``'s training state.

        A warm start with a fresh Adam moves every weight by about the learning rate in its
        first steps, whatever its gradient's usual size (the moments start at zero and the
        bias correction scales the first gradients up to full size): a restart from a trained
        model loses held-out quality before it gains (issue 12, thirteenth session). With the
        previous run's first and second moments (and its step count, so no bias correction
        inflates them) each weight moves by its own usual step from the first update. Only
        the moments are taken: the learning rate, weight decay and schedule are this run's.
        The source must have trained exactly this run's trainable parameters (same count,
        order and shapes); ValueError names the first mismatch. A parameter the source never
        updated starts fresh.
        """
        path = Path(run_dir) / run_folder.STATE_NAME
        if not path.is_file():
            raise FileNotFoundError(f'--init-optimizer {run_dir}: {path} not found (not a run '
                                    'folder)')
        state = run_folder.read_state(path)
        saved = state['optimizer']
        groups = saved.get('param_groups', [])
        ours = self.optimizer.param_groups[0]['params']  # the trainer's one group
        theirs = [index for group in groups for index in group['params']]
        if len(groups) != 1 or len(theirs) != len(ours):
            raise ValueError(f'--init-optimizer {run_dir}: its optimizer trained {len(theirs)} '
                             f'parameter tensors, this run trains {len(ours)} (another '
                             'architecture or train.trainable)')
        carried = {}  # our state-dict index (0, 1, ... in group order) -> its moments
        for number, index in enumerate(theirs):
            moments = saved['state'].get(index)  # None: it never had a gradient there
            if moments is None:
                continue
            if tuple(moments['exp_avg'].shape) != tuple(ours[number].shape):
                raise ValueError(f'--init-optimizer {run_dir}: parameter {number} has shape '
                                 f'{list(moments["exp_avg"].shape)} there, '
                                 f'{list(ours[number].shape)} here')
            carried[number] = moments
        groups = self.optimizer.state_dict()['param_groups']  # this run's rate and schedule
        self.optimizer.load_state_dict({'state': carried, 'param_groups': groups})
        self.init_from['optimizer_from'] = {'path': str(run_dir), 'step': int(state['step'])}

    # ------------------------------------------------------------------ run folder

    def _run_config(self):
        from foldpath_ros.model.config import model_config_to_dict

        return {'model': model_config_to_dict(self.model_config),
                'train': self.config.to_dict(),
                'normalization_scale': self.normalization_scale,
                'categories': self.categories, 'world_size': self.dist.world,
                'data': self.data_spec, 'init_from': self.init_from}

    def _log(self, record):
        if self.dist.is_main:
            run_folder.append_record(self.out_dir, record)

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
        run_folder.write_state(self.out_dir, {
            'step': self.step,
            'samples_seen': self.samples_seen,
            'skipped_steps': self.skipped_steps,
            'best_heldout': self.best_heldout,
            'evals_since_best': self.evals_since_best,
            'optimizer': self.optimizer.state_dict(),
            'scheduler': self.scheduler.state_dict(),
            'torch_rng': torch.get_rng_state(),
            'world_size': self.dist.world,
        })
        self._last_save_time = time.monotonic()

    def _restore(self):
        """Continue the run in ``out_dir``: weights, optimizer, schedule, counters, RNG."""
        state, run_config = run_folder.read_resumable(self.out_dir, self.config)
        self.init_from = run_config.get('init_from')
        model_path = self.out_dir / 'last.safetensors'
        # The scale of a stream run is recomputed from its categories, not read back: only
        # the architecture must match.
        loaded = self._load_weights(model_path, f'--resume: {model_path}', same_scale=False)
        model_step = loaded.metadata.get('step')
        if model_step is not None and int(model_step) != state['step']:
            raise ValueError(f'--resume: {model_path} is from step {model_step} but '
                             f'{run_folder.STATE_NAME} from step {state["step"]} (interrupted '
                             'while saving); cannot resume exactly')
        self.optimizer.load_state_dict(state['optimizer'])
        self.scheduler.load_state_dict(state['scheduler'])
        torch.set_rng_state(state['torch_rng'])
        self.step = int(state['step'])
        self.samples_seen = int(state['samples_seen'])
        self.skipped_steps = int(state.get('skipped_steps', 0))
        self.best_heldout = float(state['best_heldout'])
        self.evals_since_best = int(state['evals_since_best'])
        if self.dist.is_main:  # the steps logged after the checkpoint will be recomputed
            run_folder.drop_records_after(self.out_dir, self.step)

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

    def _batch_loss(self, loss, items, s, normalizer=None):
        """Return ``(LossTerms, TrainingOutput, PathTargets)`` of ``loss`` on ``items`` at s."""
        device = self.dist.device
        batch = collate(items)
        targets = build_targets(batch['paths'], s)
        targets.paths = targets.paths.to(device)  # (B, G, T, 6)
        terms, out = loss(batch['points'].to(device), s.to(device), targets, normalizer)
        return terms, out, targets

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

        shares = {}

        def run(start, stop):
            terms, _, _ = self._batch_loss(self.net, items[start:stop], s, normalizer)
            terms.total.backward()
            shares[start] = terms.as_floats()

        if self.dist.world == 1:
            split_threads(run, len(items), torch.device(self.dist.device))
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
        length, stop = all_reduce([longest_path_m(items), float(self._stop_requested())],
                                  max_op(), self.dist)
        self._stop_flag = stop > 0
        num_waypoints = waypoints_for_length(length, self.config,
                                             self.model_config.train_waypoints)
        s = sample_s(self.config.s_sampling, num_waypoints,
                     step_generator(self.config.seed, step))
        self.net.train()
        # Global count of GT paths (an upper bound on matched pairs, equal when G <= N):
        # dividing by it / world makes DDP's averaged gradient the global-batch gradient.
        (global_count,) = all_reduce([local_count], sum_op(), self.dist)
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
            summed = all_reduce([record[k] for k in keys], sum_op(), self.dist)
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
        prediction (fraction of samples within the F-score's δ = ``DELTA`` normalised units
        and θ = ``THETA_DEG``, ``foldpath_ros.metrics.ap_dtw``; 0 if unmatched).
        ``fshape``: the same mean of the shape F-score (``criterion.shape_quality``: samples
        near the other path's polyline, no common ``s``), which a path traced a little ahead
        of its GT along its length keeps while ``fproxy`` loses it.
        ``recall50``: fraction of GT paths whose matched prediction has ``fproxy >= 0.5`` and
        confidence >= 0.5; ``precision50``: fraction of predictions with confidence >= 0.5
        that are such a match. The forward pass is the training one with the path head for
        every query at all ``T`` (``self.heldout_loss``).
        """
        if not self.heldout_items:
            return {}
        batch_size = batch_size or self.config.batch_size
        self.model.eval()
        sums = {}
        matched_total, gt_total, good_total, conf_total, f_total = 0, 0, 0, 0, 0.0
        fshape_total = 0.0
        cos_limit = math.cos(math.radians(THETA_DEG))
        for start in range(0, len(self.heldout_items), batch_size):
            items = self.heldout_items[start:start + batch_size]
            num_waypoints = waypoints_for_length(longest_path_m(items), self.config,
                                                 self.model_config.train_waypoints)
            s = torch.linspace(-1.0, 1.0, num_waypoints)
            terms, out, targets = self._batch_loss(self.heldout_loss, items, s)
            confidences = out.logits.sigmoid()  # (B, N)
            weight = max(terms.num_matched, 1)  # undo the per-batch normalisation
            matched_total += weight
            for key, value in terms.as_floats().items():
                sums[key] = sums.get(key, 0.0) + value * weight
            batch_idx, query_idx, target_idx = out.match.batch_indices()
            pred = out.matched_poses  # (M, T, 6)
            gt = targets.paths[batch_idx, target_idx]  # (M, T, 6)
            close = torch.linalg.vector_norm(pred[..., :3] - gt[..., :3], dim=-1) < DELTA
            aligned = torch.nn.functional.cosine_similarity(pred[..., 3:], gt[..., 3:],
                                                            dim=-1) > cos_limit
            fscore = (close & aligned).float().mean(dim=-1)  # (M,)
            confident = confidences[batch_idx, query_idx] >= 0.5
            gt_total += int(targets.mask.sum())
            f_total += float(fscore.sum())
            fshape_total += float(shape_quality(pred, gt).sum())
            good_total += int(((fscore >= 0.5) & confident).sum())
            conf_total += int((confidences >= 0.5).sum())
        result = {key: value / matched_total for key, value in sums.items()}
        result.update(fproxy=f_total / max(gt_total, 1), recall50=good_total / max(gt_total, 1),
                      precision50=good_total / max(conf_total, 1),
                      fshape=fshape_total / max(gt_total, 1))
        return result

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
        (stop,) = all_reduce([stop], max_op(), self.dist)
        return stop > 0

    def _on_signal(self, signum, frame):
        self._signal_stop = True
