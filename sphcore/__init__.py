"""sphcore -- weakly-compressible SPH after Nishiura, Furuichi & Sakaguchi (2015), Cython/OpenMP kernels.

    import sphcore
    scene = sphcore.scenes.dam_break(dim=2, dx=0.01)
    sim = sphcore.Simulation(scene, strategy="reftable", precision="float64")
    sim.run(t_end=0.5, output="out.h5", every=0.01)
    res = sphcore.load("out.h5")
"""
__version__ = "0.1.0"

from . import probe, reference, scenes  # noqa: E402

try:
    from ._openmp import effective_threads, openmp_info  # noqa: E402
except ImportError as _exc:   # the source tree, unbuilt, shadowing an installed sphcore (cwd on sys.path)
    import os as _os

    _here = _os.path.dirname(_os.path.abspath(__file__))
    if not _os.path.exists(_os.path.join(_os.path.dirname(_here), "setup.py")):
        raise
    raise ImportError(f"sphcore is imported from its source tree ({_here}), whose kernels are not built "
                      f"({_exc}): run from another directory to use the installed sphcore (`pip install .`), or "
                      f"build the tree in place: `pip install -e .` (or `python setup.py build_ext "
                      f"--inplace`)") from None
from .scene import Damping, FieldError, Motion, Physics, Run, Scene  # noqa: E402
from .simulation import Cancelled, CompressibilityWarning, PrecisionWarning, Simulation, SimulationDiverged, TimeStepWarning  # noqa: E402
from .state import ParticleState  # noqa: E402


#: submodules imported on first use (h5py, matplotlib): ``sphcore.io`` after ``import sphcore`` was an
#: AttributeError until load() had run; and the reader's error, which a caller catches
_LAZY = {"io": ("sphcore.io", None), "plot": ("sphcore.plot", None), "tradeoff": ("sphcore.tradeoff", None),
         "cli": ("sphcore.cli", None), "ResultsFileError": ("sphcore.io", "ResultsFileError"),
         "CheckpointError": ("sphcore.io", "CheckpointError")}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        module, attr = _LAZY[name]
        mod = importlib.import_module(module)
        return mod if attr is None else getattr(mod, attr)
    raise AttributeError(f"module 'sphcore' has no attribute {name!r}")


def load(path):
    """Open a results file written by Simulation.run (lazy: frames are read on demand)."""
    from .io import load as _load

    return _load(path)


def build_info() -> dict:
    """How the extensions were built (flags, OpenMP), what OpenMP reports now, and the instruction sets
    the kernels use: `simd` the cell walk's (the best this CPU has, `simd_cpu`, capped by SPHCORE_SIMD
    when it is set), `simd_rows` the reftable row kernels' (row_isa(): AVX2 on AMD's AVX-512 cores; capped
    the same way, or SPHCORE_SIMD_ROWS's). `simd_env_error` is None, or the message a Simulation would
    refuse to start with because SPHCORE_SIMD or SPHCORE_SIMD_ROWS holds an unknown name (the figures
    above then ignore that variable)."""
    try:
        from ._build_info import BUILD_INFO
    except ImportError:  # pragma: no cover - source tree without a build
        BUILD_INFO = {}
    from .interaction import STENCIL_ISAS, isa_index, row_isa, stencil_isa
    from .simulation import simd_env

    chosen, errors = {}, []
    for name in ("SPHCORE_SIMD", "SPHCORE_SIMD_ROWS"):
        try:
            chosen[name] = simd_env(name)
        except ValueError as exc:
            chosen[name] = None
            errors.append(str(exc))
    cap = chosen["SPHCORE_SIMD"]
    used = STENCIL_ISAS[isa_index(cap)] if cap is not None else stencil_isa()
    rows = row_isa(used, chosen["SPHCORE_SIMD_ROWS"])
    return {**BUILD_INFO, **openmp_info(), "simd": used, "simd_cpu": stencil_isa(), "simd_rows": rows,
            "simd_env_error": "; ".join(errors) or None}


__all__ = ["Cancelled", "CheckpointError", "CompressibilityWarning", "Damping", "FieldError", "Motion", "ParticleState", "PrecisionWarning", "Physics", "ResultsFileError", "Run",
           "Scene", "Simulation", "SimulationDiverged", "TimeStepWarning", "build_info", "effective_threads", "load", "openmp_info", "probe",
           "reference", "scenes", "__version__"]
