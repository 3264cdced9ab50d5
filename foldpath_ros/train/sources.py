"""
Where the training batches come from: a map dataset or the procedural stream, sharded by rank.

Both sources yield, for ``(epoch, skip)``, this rank's item lists of the epoch's steps from
step ``skip`` on, so a resumed run picks up mid-epoch exactly. Map datasets go through a
:class:`torch.utils.data.DistributedSampler` (also with one process, so the global batch of a
step is the same whatever the world size); streaming datasets shard by rank themselves
(:class:`StreamWindow`). :func:`collate` stacks items for the network.
"""
import itertools
import signal

import numpy as np
import torch


def collate(items):
    """Stack items into ``{'points': (B, P, 3), 'paths': list of lists of (K, 6) tensors}``."""
    points = torch.stack([torch.as_tensor(np.asarray(item['points']), dtype=torch.float32)
                          for item in items])  # (B, P, 3)
    paths = [[torch.as_tensor(np.asarray(path), dtype=torch.float32) for path in item['paths']]
             for item in items]
    return {'points': points, 'paths': paths}


def _identity_collate(items):
    return items


def _leave_stop_signals_to_the_trainer(_worker_id):
    """
    Ignore SIGINT and SIGTERM in a DataLoader worker (its worker_init_fn).

    Ctrl-C reaches the whole foreground process group and ``systemctl stop`` (or ``pkill -f``)
    every process of the run; a worker that died of it would crash the main process before it
    saved, instead of letting the trainer's handler stop at the step's end and save.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)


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
                            drop_last=True, persistent_workers=False,
                            worker_init_fn=_leave_stop_signals_to_the_trainer)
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
                            prefetch_factor=4 * self.local_batch if self.config.workers else None,
                            worker_init_fn=_leave_stop_signals_to_the_trainer)
        items = iter(loader)
        while True:
            batch = list(itertools.islice(items, self.local_batch))
            if len(batch) < self.local_batch:
                return
            yield batch
