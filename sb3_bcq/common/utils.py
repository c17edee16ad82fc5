"""Small torch helpers shared by the algorithms."""

from __future__ import annotations

import ctypes
import functools
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path

import torch as th
from torch import nn


def require_fused(optimizers: Iterable[th.optim.Optimizer], purpose: str) -> None:
    """
    Raise unless every optimizer is a fused one: only those read a device-side ``found_inf`` flag and keep their
    step counters on the device, which deferred checks and CUDA graphs rely on.

    :param optimizers: the optimizers
    :param purpose: what needs them, for the error (e.g. ``"CUDA graphs"``)
    """
    not_fused = [type(opt).__name__ for opt in optimizers if not opt.defaults.get("fused")]
    if not_fused:
        raise ValueError(f"{purpose} need fused optimizers, got {', '.join(not_fused)}")


# The smallest normal float32 is about 1.18e-38: this one is subnormal, and flushed to zero when flushing is on.
_SUBNORMAL = 1e-39
# Well above torch's grain size (32768 elements) times the thread count: an elementwise kernel this large is split
# between every intra-op thread.
_PARALLEL_ELEMENTS = 1 << 20


def denormals_flushed(every_thread: bool = False) -> bool:
    """
    Whether the CPU flushes subnormal floats to zero now. torch can set the mode but has no getter, so a subnormal
    is multiplied by one and the result read.

    :param every_thread: whether every intra-op thread flushes too (a product large enough to be split between
        all of torch's threads, every element of which must read zero), not only the calling thread
    """
    if every_thread:
        return bool(((th.full((_PARALLEL_ELEMENTS,), _SUBNORMAL) * 1.0) == 0.0).all())
    return bool((th.tensor([_SUBNORMAL]) * 1.0).item() == 0.0)


# libgomp's entry point for a parallel region: GOMP_parallel(fn, data, num_threads, flags) runs fn(data) once on
# each thread of the team, the calling thread included.
_TEAM_FUNCTION = ctypes.CFUNCTYPE(None, ctypes.c_void_p)
# The largest thread count set_flush_denormal has seen (see there).
_LARGEST_TEAM = 1


@functools.cache
def _openmp_runtime() -> ctypes.CDLL | None:
    """The libgomp that torch's CPU kernels run their threads on, when torch's parallel backend is OpenMP."""
    if "OpenMP" not in th.__config__.parallel_info().split("ATen parallel backend:")[-1].splitlines()[0]:
        return None
    try:
        # torch's wheel bundles libgomp (possibly under a hashed name); the one already mapped into this process
        # is the one whose threads run the kernels.
        with open("/proc/self/maps") as maps:
            paths = {line.split()[-1] for line in maps if "libgomp" in line}
        # torch's own copy first, should another libgomp be mapped too.
        ranked = sorted(paths, key=lambda path: (not path.startswith(str(Path(th.__file__).parent)), path))
        library = ctypes.CDLL(ranked[0]) if ranked else None
        if library is not None:
            library.GOMP_parallel.argtypes = [_TEAM_FUNCTION, ctypes.c_void_p, ctypes.c_uint, ctypes.c_uint]
            library.GOMP_parallel.restype = None
        return library
    except (OSError, AttributeError):
        return None


def set_flush_denormal(mode: bool) -> None:
    """
    ``torch.set_flush_denormal(mode)`` on the calling thread and on each of torch's intra-op threads.

    The flush-to-zero mode is a per-thread CPU register, and torch's setter writes only the caller's: with more
    than one thread, the threads that compute the rest of every matrix product and elementwise kernel kept
    computing on subnormals at full cost (measured: a 512x512 product of subnormals, 2 threads, 361 ms flushed
    with torch's setter alone, 3 ms with this one). Here the mode is also set from inside one OpenMP parallel region
    of torch's own runtime, which runs on the same pool of threads as its kernels. Without an OpenMP runtime (other
    builds and platforms) only the calling thread is set, as torch does.

    :param mode: flush subnormals to zero (True) or compute on them (False)
    """
    global _LARGEST_TEAM
    th.set_flush_denormal(mode)
    # Every thread the pool has had: a pool resized smaller keeps its other threads for the next larger count.
    _LARGEST_TEAM = max(_LARGEST_TEAM, th.get_num_threads())
    runtime = _openmp_runtime()
    if runtime is None or _LARGEST_TEAM < 2:
        return
    runtime.GOMP_parallel(_TEAM_FUNCTION(lambda _: th.set_flush_denormal(mode)), None, _LARGEST_TEAM, 0)


@contextmanager
def flush_denormal(enabled: bool = True) -> Iterator[None]:
    """
    Flush subnormal floats to zero on the CPU for the enclosed block, then restore the mode found on entry.

    x86 CPUs compute on subnormal floats 10-100 times slower than on normal ones; weight decay drives unused weights
    toward zero through the subnormal range, and training then slows several-fold after a few thousand steps.
    Flushing changes only values below 1.2e-38, far under float32's resolution of the weights and activations they
    are added to. CUDA devices are unaffected either way. The mode is set on every thread torch computes on
    (:func:`set_flush_denormal`).

    :param enabled: flush inside the block (False: leave the mode as it is)
    """
    if not enabled:
        yield
        return
    previous = denormals_flushed()
    set_flush_denormal(True)
    try:
        yield
    finally:
        set_flush_denormal(previous)


@contextmanager
def frozen(module: nn.Module) -> Iterator[nn.Module]:
    """
    Build the graph of the enclosed forward passes without gradients for ``module``'s parameters: gradients still
    flow through it to its inputs, but the weight-gradient matrix products its optimizer would discard are skipped.

    :param module: the network whose parameters are not trained by the enclosed loss
    """
    # Only leaves can have their flag toggled. Under torch.func.functional_call (StackedBCQ) the module's parameters
    # are slices of stacked tensors, computed from the leaves: freezing them is then a no-op, and the caller decides
    # what is differentiated (it passes the networks it does not train detached, and asks autograd for its leaves).
    params = [p for p in module.parameters() if p.requires_grad and p.is_leaf]
    for param in params:
        param.requires_grad_(False)
    try:
        yield module
    finally:
        for param in params:
            param.requires_grad_(True)
