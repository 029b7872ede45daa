import os
import signal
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


@pytest.fixture
def sigint_handler():
    """Run the test under the given SIGINT handler, whatever the process started with (a shell's
    background job, e.g. `.ci/run &` without job control, inherits SIGINT ignored, and Python then
    installs no KeyboardInterrupt handler); restored afterwards."""
    saved = []

    def use(handler):
        saved.append(signal.signal(signal.SIGINT, handler))

    yield use
    if saved:
        signal.signal(signal.SIGINT, saved[0])
