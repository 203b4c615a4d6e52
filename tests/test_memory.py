"""Freed heap memory is kept for reuse (train.memory)."""

from __future__ import annotations

import resource
import sys

import numpy as np
import pytest

from geodt.train.memory import reuse_freed_memory

PAGES_OF_16_MIB = (16 << 20) // 4096


def faults_of_a_16_mib_array() -> int:
    """Minor page faults of allocating, filling and freeing a 16 MiB array."""
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    block = np.ones(4 << 20, np.float32)
    del block
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_a_freed_block_is_reused_without_page_faults() -> None:
    assert reuse_freed_memory()
    faults_of_a_16_mib_array()  # the first one grows the heap
    assert faults_of_a_16_mib_array() < PAGES_OF_16_MIB // 20
