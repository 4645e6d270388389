"""The process a job runs in: the device, torch's threads and the allocator."""
from __future__ import annotations

import os
import sys

import torch

from .errors import AngieInputError


def resolve_device(name: str) -> torch.device:
    if name in ("auto", None):
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise AngieInputError("device 'cuda' was asked for but torch sees no CUDA GPU; "
                              "choose 'auto' or 'cpu'")
    if name not in ("cpu", "cuda"):
        raise AngieInputError(f"device '{name}' is not one of auto, cpu, cuda")
    return torch.device(name)



def cpu_cores() -> int:
    """The number of cores this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3


_LIBC = None


def _libc():
    global _LIBC
    if _LIBC is None:
        _LIBC = False
        if sys.platform.startswith("linux"):
            try:
                import ctypes
                import ctypes.util
                lib = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
                if hasattr(lib, "mallopt") and hasattr(lib, "malloc_trim"):     # glibc
                    _LIBC = lib
            except OSError:
                pass
    return _LIBC


def release_memory() -> None:
    """Give the allocator's free memory back to the system (glibc's malloc_trim): called
    after the stages whose temporaries grow with the audio, since `tune_allocator` keeps
    freed blocks otherwise."""
    lib = _libc()
    if lib:
        lib.malloc_trim(0)


def tune_allocator() -> bool:
    """glibc only: serve large blocks from the heap and keep freed blocks for reuse.

    By default every block over 128 KB (rising to at most 32 MB) is a fresh mmap that
    the kernel zero-fills page by page on first touch and unmaps when freed, so at
    256 x 256 every frame costs some 80 000 page faults (measured: about 5% of the CPU
    time of the networks).  With a 1 GB mmap threshold and no trimming the blocks of one
    batch are reused by the next and the resident size stays at the peak of one batch.
    Nothing changes numerically.  Returns whether the allocator took the settings."""
    import ctypes
    lib = _libc()
    if not lib:
        return False
    for limit in (1 << 30, 32 << 20):
        if lib.mallopt(_M_MMAP_THRESHOLD, ctypes.c_int(limit)):
            lib.mallopt(_M_TRIM_THRESHOLD, ctypes.c_int(limit))
            return True
    return False


def setup_worker(threads: int | None = None) -> dict:
    """What a worker process does once before a job: torch's intra-op threads on every
    core it may use (or `threads`, or $ANGIE_THREADS) and `tune_allocator`.  The
    command line (`python -m core infer|bench`) also asks OpenMP to let idle threads
    sleep (OMP_WAIT_POLICY=PASSIVE, see cli.py) so a busy machine does not make the
    threads spin against each other.  Returns what was set."""
    n = int(threads or 0) or int(os.environ.get("ANGIE_THREADS", "0") or 0) or cpu_cores()
    torch.set_num_threads(n)
    return {"threads": n, "allocator_tuned": tune_allocator(),
            "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", "")}


