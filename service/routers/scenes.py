"""/scenes: the scene builders a job can name (``scene.builder.name``), with parameters and docs."""
from __future__ import annotations

from fastapi import APIRouter

from ..models import SceneInfo
from ..store import clean

router = APIRouter(tags=["scenes"])


@router.get("/scenes", operation_id="list_scenes", response_model=list[SceneInfo], summary="Scene builders")
def list_scenes():
    import sphcore

    return [SceneInfo(name=name, params=clean(entry.params), limits=entry.limits,
                      params_schema=clean(entry.params_schema), doc=entry.doc)
            for name, entry in sorted(sphcore.scenes.BUILDERS.items())]
