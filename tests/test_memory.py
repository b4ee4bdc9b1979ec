"""The process memory setting: freed memory is kept for reuse, not mapped afresh."""

import os
import subprocess
import sys

import pytest

from pddm_torchrl.memory import retain_freed_memory

# Allocates and frees a 100 MB tensor 20 times (the heap settles), then 10 times more: prints
# the page faults per allocation of those 10.
_FAULTS_PER_ALLOCATION = """
import resource, sys, torch
from pddm_torchrl.memory import retain_freed_memory
if sys.argv[1] == "retain":
    assert retain_freed_memory()
for _ in range(20):
    torch.ones(25_000_000)
start = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(10):
    torch.ones(25_000_000)
print((resource.getrusage(resource.RUSAGE_SELF).ru_minflt - start) / 10)
"""


def faults_per_allocation(mode: str) -> float:
    environment = {
        name: value for name, value in os.environ.items() if not name.startswith("MALLOC_")
    }
    result = subprocess.run(
        [sys.executable, "-c", _FAULTS_PER_ALLOCATION, mode],
        env=environment,
        capture_output=True,
        text=True,
        check=True,
    )
    return float(result.stdout)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt: Linux only")
def test_freed_memory_is_reused_without_page_faults():
    # 100 MB is 24k pages of 4 KiB: by default each allocation maps them afresh.
    assert faults_per_allocation("default") > 10_000
    assert faults_per_allocation("retain") < 100


def test_thresholds_are_exported_to_child_processes(monkeypatch):
    for name in ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_"):
        monkeypatch.delenv(name, raising=False)
    retain_freed_memory(1 << 28)
    assert os.environ["MALLOC_MMAP_THRESHOLD_"] == str(1 << 28)
    assert os.environ["MALLOC_TRIM_THRESHOLD_"] == str(1 << 28)


@pytest.mark.parametrize("limit", [0, -1, 2**31, 1.5, True])
def test_bad_limit_names_the_accepted_values(limit):
    with pytest.raises(ValueError, match=r"limit_bytes must be an integer in \[1, 2\*\*31 - 1\]"):
        retain_freed_memory(limit)
