"""/v1/components: the farm's processes as their supervisor and heartbeats report them."""

from __future__ import annotations

import time
from typing import Any

from fastapi import APIRouter, Depends

from ..deps import BackendDep, require_token
from ..schemas import ComponentPublic, Error

router = APIRouter(
    prefix="/v1/components", tags=["components"], dependencies=[Depends(require_token)]
)


def component_views(
    records: list[dict[str, Any]], now: float | None = None
) -> list[ComponentPublic]:
    """Records whose writer stopped reporting (a killed ``farm up``, a dead merger) are
    shown as ``lost`` after three missed beats, whatever state they last claimed."""
    now = time.time() if now is None else now
    out = []
    for r in records:
        every = float(r.get("heartbeat_seconds") or 2.0)
        updated = float(r.get("updated_at") or 0.0)
        state = str(r.get("state") or "unknown")
        if now - updated > 3 * every + 5:
            state = "lost"
        out.append(
            ComponentPublic(
                name=str(r["name"]),
                supervisor=r.get("supervisor") or None,
                instance=r.get("instance") or None,
                host=str(r.get("host") or ""),
                state=state,
                pid=r.get("pid"),
                restarts=int(r.get("restarts") or 0),
                restarts_last_window=int(r.get("restarts_last_window") or 0),
                window_seconds=r.get("window_seconds"),
                last_exit=r.get("last_exit"),
                last_exit_at=r.get("last_exit_at"),
                updated_at=updated,
            )
        )
    return out


@router.get(
    "",
    response_model=list[ComponentPublic],
    responses={401: {"model": Error}},
    summary="Farm components: supervised processes (farm up) and service heartbeats",
)
def list_components(backend: BackendDep) -> list[ComponentPublic]:
    return component_views(backend.list_components())
