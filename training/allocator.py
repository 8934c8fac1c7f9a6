"""Keep the memory that training frees for its next update, instead of handing it back to the system.

Each gradient update allocates its activations and gradients afresh (tens of MB on IMPALA's torso at
a batch of 64) and frees them at its end. By default glibc's malloc serves the largest of them with
a mapping of their own, unmapped when freed, and gives free memory at the top of its heap back to
the kernel: the next update's first touch of each 4 KB page is then a page fault, the page zeroed
again. With both thresholds raised, what an update frees stays in the heap for the next one. It
costs no peak memory (what is kept never exceeds what was in use at once before); the replay buffer
and other arrays over 2 GB still get mappings of their own.
"""

import ctypes
import ctypes.util

M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # mallopt's parameter numbers (glibc's malloc.h)
KEEP = 2**31 - 1  # bytes: free heap kept, and the smallest allocation mapped apart (mallopt takes an int)


def keep_freed_memory():
    """Raise glibc's trim and mmap thresholds for this process; return whether both were set (False
    where the C library is not glibc, as on macOS, Windows or musl: nothing is changed there)."""
    try:
        mallopt = ctypes.CDLL(ctypes.util.find_library("c")).mallopt
    except (OSError, AttributeError, TypeError):
        return False
    return mallopt(M_TRIM_THRESHOLD, KEEP) == 1 and mallopt(M_MMAP_THRESHOLD, KEEP) == 1
