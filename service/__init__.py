"""sphcore job service: a FastAPI app that queues simulation runs, runs each in its own worker process,
reports progress and per-module timings live, and serves the HDF5 results.

    from service.main import create_app, serve
    serve(host="127.0.0.1", port=8000, data_dir="sphcore-data")     # what `sphcore serve` calls
"""
from .settings import Settings

__all__ = ["Settings", "create_app", "serve"]


def __getattr__(name):  # lazy: the worker process imports service.* without FastAPI/uvicorn
    if name in ("create_app", "serve"):
        from . import main

        return getattr(main, name)
    raise AttributeError(name)
