"""
CPU thread use of the inference path: small ops run faster without OpenMP fork/joins.

Measured on the 2-core target machine: at ``torch.set_num_threads(2)`` an elementwise op on a
[768, 256] block or a decoder-sized matmul takes 2-3x LONGER than on one thread (the OpenMP
fork/join costs more than the op), so the cache-blocked path head ran no faster on 2 threads
than on 1. :func:`split_threads` instead gives each thread its own share of the work, run
single-threaded on its own Python thread; :func:`torch_threads` runs a block of small ops
single-threaded. Both restore the caller's thread count afterwards. The count is process-wide
in torch, so other Python threads running torch ops meanwhile see it too (they still run,
only single-threaded).
"""
from concurrent.futures import ThreadPoolExecutor, wait
import contextlib

import torch

# Below this many floats of head activations, splitting over Python threads does not pay.
SPLIT_MIN_FLOATS = 1 << 20
_POOL = {}  # {'executor': ThreadPoolExecutor, 'workers': int} once created


def _pool(workers):
    """Return the module's thread pool, with at least ``workers`` threads."""
    if _POOL.get('workers', 0) < workers:
        if _POOL:
            _POOL['executor'].shutdown(wait=False)
        _POOL.update(executor=ThreadPoolExecutor(workers, thread_name_prefix='foldpath'),
                     workers=workers)
    return _POOL['executor']


def split_threads(run, items, device, floats=None):
    """
    Call ``run(start, stop)`` over ``range(items)``, split over ``torch.get_num_threads()``.

    With one torch thread, off the CPU, or under ``SPLIT_MIN_FLOATS`` of ``floats`` (the
    work's size, when given), this is ``run(0, items)``. Otherwise torch runs single-threaded
    for the duration (restored after) and each of the ``k`` contiguous ranges runs on its own
    Python thread (the caller's and ``k - 1`` pool threads; torch ops and numpy ufuncs release
    the GIL), in the caller's grad / inference mode. ``run`` must write disjoint outputs per
    range (or accumulate where that is thread-safe, as autograd's ``.grad`` accumulation is).
    """
    saved = torch.get_num_threads()
    threads = min(saved, items)
    small = floats is not None and floats < SPLIT_MIN_FLOATS
    if threads < 2 or device.type != 'cpu' or small:
        run(0, items)
        return
    bounds = [round(items * k / threads) for k in range(threads + 1)]
    inference = torch.is_inference_mode_enabled()
    grad = torch.is_grad_enabled()

    def task(start, stop):
        torch.set_num_threads(1)  # this thread's MKL setting (thread-local) as well
        with torch.inference_mode() if inference else torch.set_grad_enabled(grad):
            run(start, stop)

    torch.set_num_threads(1)
    futures = []
    try:
        futures = [_pool(threads - 1).submit(task, bounds[k], bounds[k + 1])
                   for k in range(1, threads)]
        run(bounds[0], bounds[1])
    finally:
        wait(futures)  # before restoring the count, also when ``run`` raised
        torch.set_num_threads(saved)
    for future in futures:
        future.result()  # re-raises a pool thread's exception


@contextlib.contextmanager
def torch_threads(count):
    """Run the block with at most ``count`` torch threads; restore the count afterwards."""
    saved = torch.get_num_threads()
    if saved <= count:
        yield
        return
    torch.set_num_threads(count)
    try:
        yield
    finally:
        torch.set_num_threads(saved)
