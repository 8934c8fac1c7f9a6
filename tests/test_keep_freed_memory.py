"""atari_model.keep_freed_memory: memory freed by one pass is reused by the next, without page faults."""

import platform
import subprocess
import sys

import pytest

from conftest import ROOT

# In a process of its own (the test's would keep the setting): 30 times, a 40 MB array and a smaller
# one written and freed, as an update's activations are; prints the page faults that took.
CYCLES = """
import resource, sys
import numpy as np
sys.path.insert(0, {root!r})
import atari_model
print(atari_model.keep_freed_memory() if {keep} else None)
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(30):
    a, b = np.ones(40 << 20, np.uint8), np.ones(13 << 20, np.uint8)
    del a, b
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def page_faults(keep):
    run = subprocess.run([sys.executable, "-c", CYCLES.format(root=ROOT, keep=keep)],
                         capture_output=True, text=True, timeout=60, check=True)
    was_set, faults = run.stdout.split()
    return was_set, int(faults)


@pytest.mark.skipif(platform.system() != "Linux" or platform.libc_ver()[0] != "glibc", reason="glibc's malloc only")
def test_freed_memory_is_reused_without_page_faults():
    was_set, kept = page_faults(keep=True)
    assert was_set == "True"
    # glibc's own thresholds hand the 40 MB back each time, and each cycle faults it in again
    # (4 KB pages, or 2 MB ones where transparent huge pages back the array)
    assert kept * 5 < page_faults(keep=False)[1]
