"""Build the Cython/OpenMP kernels.

Environment switches:
  SPHCORE_DEBUG=1    rebuild with boundscheck / wraparound / initializedcheck on and -O0 -g
  SPHCORE_NATIVE=1   add -march=native (off by default: wheels stay portable)
  SPHCORE_NO_OPENMP=1  build without OpenMP (one thread); also chosen automatically when the
                     compiler cannot compile an OpenMP test program
  SPHCORE_BUILD_JOBS=N  compile the extension modules N at a time (default: one per available core;
                     `build_ext -j N` on the command line wins over both)
"""
import glob
import os
import sys
import tempfile
import textwrap
import warnings

import numpy as np
from Cython.Build import cythonize
from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext
from setuptools.command.build_py import build_py

MODULES = ["_openmp", "cells", "pairs", "interaction", "update"]
DEBUG = os.environ.get("SPHCORE_DEBUG", "0") not in ("", "0")
NATIVE = os.environ.get("SPHCORE_NATIVE", "0") not in ("", "0")
NO_OPENMP = os.environ.get("SPHCORE_NO_OPENMP", "0") not in ("", "0")


def _compiler_has_openmp():
    """Compile and link a tiny OpenMP program with the default compiler."""
    if NO_OPENMP:
        return False
    from setuptools._distutils.ccompiler import new_compiler
    from setuptools._distutils.sysconfig import customize_compiler

    cc = new_compiler()
    customize_compiler(cc)
    src = textwrap.dedent(
        """
        #include <omp.h>
        int main(void) { int n = 0;
        #pragma omp parallel reduction(+:n)
          n += 1;
          return n > 0 ? 0 : 1; }
        """
    )
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "t.c")
        with open(path, "w") as f:
            f.write(src)
        try:
            objs = cc.compile([path], output_dir=tmp, extra_postargs=["-fopenmp"])
            cc.link_executable(objs, os.path.join(tmp, "t"), extra_postargs=["-fopenmp"])
        except Exception:  # noqa: BLE001 - any failure means "no OpenMP"
            return False
    return True


HAVE_OPENMP = _compiler_has_openmp()
if not HAVE_OPENMP:
    warnings.warn("sphcore: building WITHOUT OpenMP, kernels will run on one thread", stacklevel=1)

compile_args = ["-O0", "-g"] if DEBUG else ["-O3", "-fno-math-errno"]
if NATIVE:
    compile_args.append("-march=native")
link_args = []
if HAVE_OPENMP:
    compile_args.append("-fopenmp")
    link_args.append("-fopenmp")
compile_args += ["-Wno-unused-function", "-Wno-maybe-uninitialized", "-Wno-unreachable-code"]

macros = [("NPY_NO_DEPRECATED_API", "NPY_1_7_API_VERSION")]

extensions = [
    Extension(
        f"sphcore.{name}",
        [f"sphcore/{name}.pyx"],
        include_dirs=[np.get_include(), "sphcore"],
        extra_compile_args=compile_args,
        extra_link_args=link_args,
        define_macros=macros,
        depends=["sphcore/kernel.pxd", *sorted(glob.glob("sphcore/_*.h"))],   # every C header: an edit rebuilds
    )
    for name in MODULES
]

directives = {
    "language_level": "3",
    "boundscheck": DEBUG,
    "wraparound": DEBUG,
    "initializedcheck": DEBUG,
    "cdivision": not DEBUG,
    "nonecheck": DEBUG,
    "embedsignature": True,
}

BUILD_INFO = {
    "debug": DEBUG,
    "native": NATIVE,
    "openmp": HAVE_OPENMP,
    "compile_args": compile_args,
    "python": sys.version.split()[0],
}


#: what a build's switches change in the compiled modules (BUILD_INFO's other keys do not)
SWITCHES = ("debug", "native", "openmp", "compile_args")


def _switches_changed():
    """True unless sphcore/_build_info.py records a build with these switches.  Cython and setuptools compare
    file times only, so `SPHCORE_DEBUG=1 python setup.py build_ext --inplace` after a normal build compiled
    nothing (and --force recompiled the old, unchecked C at -O0) while _build_info.py said "debug"; the
    sdist's generated C comes from a default build too.  A change (or no record) re-cythonizes and rebuilds."""
    ns = {}
    try:
        with open(os.path.join("sphcore", "_build_info.py")) as f:
            exec(f.read(), ns)   # noqa: S102 - our own generated file: one dict literal
    except (OSError, SyntaxError):
        return True
    last = ns.get("BUILD_INFO")
    return not isinstance(last, dict) or any(last.get(k) != BUILD_INFO[k] for k in SWITCHES)


FORCE = _switches_changed()


def _build_jobs():
    """How many extension modules to compile at once: SPHCORE_BUILD_JOBS, else one per core this process may
    use.  The modules are independent C files: on two cores the compile alone took 108 s against 143 s serial
    (interaction.c, the largest, bounds it) and a whole `pip wheel` 117 s against 225 s."""
    text = os.environ.get("SPHCORE_BUILD_JOBS", "").strip()
    if text:
        jobs = int(text) if text.isdecimal() else 0
        if jobs < 1:
            sys.exit(f"SPHCORE_BUILD_JOBS must be a whole number >= 1, got {text!r}")
        return jobs
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


class BuildExtWithInfo(build_ext):
    """Write sphcore/_build_info.py so the package can report how it was built; compile the modules in
    parallel unless told otherwise (`-j N` or SPHCORE_BUILD_JOBS)."""

    def finalize_options(self):
        super().finalize_options()
        if FORCE:
            self.force = True
        if self.parallel is None:
            jobs = _build_jobs()
            self.parallel = jobs if jobs > 1 else None

    def run(self):
        text = "# generated by setup.py\nBUILD_INFO = " + repr(BUILD_INFO) + "\n"
        for base in {os.path.join(self.build_lib, "sphcore"), "sphcore"}:
            os.makedirs(base, exist_ok=True)
            with open(os.path.join(base, "_build_info.py"), "w") as f:
                f.write(text)
        super().run()


class BuildPyWithBench(build_py):
    """Ship the benchmark (bench/bench.py, outside the package) in the wheel as sphcore/_bench/bench.py, so that
    `sphcore bench` works from any install, not only from a checkout."""

    def run(self):
        super().run()
        dest = os.path.join(self.build_lib, "sphcore", "_bench")
        os.makedirs(dest, exist_ok=True)
        self.copy_file(os.path.join("bench", "bench.py"), os.path.join(dest, "bench.py"))


setup(
    ext_modules=cythonize(
        extensions,
        compiler_directives=directives,
        force=FORCE,
    ),
    cmdclass={"build_ext": BuildExtWithInfo, "build_py": BuildPyWithBench},
)
