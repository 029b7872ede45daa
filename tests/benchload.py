"""bench/bench.py loaded as a module (it is a script, not part of the package)."""
import importlib.util
import os


def load_bench(name: str = "sphcore_bench"):
    path = os.path.join(os.path.dirname(__file__), "..", "bench", "bench.py")
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod
