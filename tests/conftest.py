import os
import sys

sys.path.insert(0, os.path.dirname(__file__))

import pytest  # noqa: E402


@pytest.fixture(autouse=True)
def _all_requested_threads(monkeypatch):
    """The tests' particle sets are small (hundreds): without this, Simulation would run them on one
    thread (min_particles_per_thread) and the tests comparing thread counts would not reach the
    parallel code.  test_kernels.test_small_runs_use_fewer_threads checks the rule itself."""
    import sphcore

    monkeypatch.setattr(sphcore.Simulation, "min_particles_per_thread", 0)
