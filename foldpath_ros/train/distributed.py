"""
Process-group helpers: joining the ``torchrun`` group and all-reducing a few floats.

Without ``torchrun`` (``WORLD_SIZE`` unset or 1) everything is the identity on one process.
"""
from dataclasses import dataclass
import os

import torch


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


def all_reduce(values, op, dist_info):
    """All-reduce a list of floats across ranks (identity on one process)."""
    if dist_info.world == 1:
        return list(values)
    import torch.distributed as dist

    tensor = torch.tensor(values, dtype=torch.float64,
                          device=dist_info.device if dist_info.device.startswith('cuda')
                          else 'cpu')
    dist.all_reduce(tensor, op=op)
    return tensor.cpu().tolist()


def max_op():
    """Return the all-reduce MAX operation (torch.distributed imported only when used)."""
    import torch.distributed as dist

    return dist.ReduceOp.MAX


def sum_op():
    """Return the all-reduce SUM operation (torch.distributed imported only when used)."""
    import torch.distributed as dist

    return dist.ReduceOp.SUM
