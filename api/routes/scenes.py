"""/v1/scenes: the built-in scenes a job can name."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Request
from fastapi.concurrency import run_in_threadpool

from ..deps import get_kernel, require_token
from ..intake import builtin_names
from ..schemas import Error, SceneList

router = APIRouter(prefix="/v1/scenes", tags=["scenes"], dependencies=[Depends(require_token)])


@router.get(
    "", response_model=SceneList, responses={401: {"model": Error}}, summary="Built-in scenes"
)
async def list_scenes(request: Request) -> SceneList:
    kernel = await run_in_threadpool(get_kernel, request)
    return SceneList(scenes=sorted(builtin_names(kernel)))
