"""/health: liveness, version, OpenMP and queue state."""
from __future__ import annotations

import os

from fastapi import APIRouter, Depends

from ..dependencies import get_settings, get_store, get_supervisor
from ..models import Health
from ..store import clean

router = APIRouter(tags=["health"])


@router.get("/health", operation_id="health", response_model=Health, summary="Service health")
def health(settings=Depends(get_settings), store=Depends(get_store), supervisor=Depends(get_supervisor)):
    import sphcore

    counts = store.counts()
    return Health(ok=True, version=sphcore.__version__, openmp=clean(sphcore.openmp_info()),
                  cpu_count=os.cpu_count() or 1, queue_length=counts["queued"], running=counts["running"],
                  max_concurrent=settings.max_concurrent, counts=counts)
