"""A learner's process reuses freed tensor memory instead of faulting it in anew.

Run in a fresh interpreter: this test process has built learners already, which set it."""

from __future__ import annotations

import json
import platform
import subprocess
import sys

import pytest

PROBE = """
import json, resource, torch
from rode.config import build_config, map_preset
from rode.envs.registry import env_spec
from rode.learner import Learner

def fewest_faults_of_a_block():
    # A 64 MB tensor's first touch a few times in turn: the later ones can reuse the memory
    # the earlier ones freed.
    faults = []
    for _ in range(4):
        before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        torch.empty(16 << 20).fill_(1.0)
        faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
    return min(faults)

default = fewest_faults_of_a_block()
Learner(env_spec("toy/rendezvous"), build_config("toy/rendezvous", map_preset("toy/rendezvous")))
print(json.dumps({"default": default, "learner": fewest_faults_of_a_block()}))
"""


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="mallopt is glibc's")
def test_a_learner_process_reuses_freed_blocks() -> None:
    out = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, check=True)
    faults = json.loads(out.stdout.strip().splitlines()[-1])
    pages = (64 << 20) // 4096
    assert faults["default"] > pages // 2  # glibc maps a block this large afresh each time
    assert faults["learner"] < pages // 20
