"""FastAPI dependencies: settings, the state store, the result store, the kernel, auth."""

from __future__ import annotations

import secrets
from typing import Annotated

from fastapi import Depends, HTTPException, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from mltfarm.services.kernel_api import Kernel
from mltfarm.services.queue.base import Backend
from mltfarm.services.settings import FarmSettings
from mltfarm.services.storage import Storage

_bearer = HTTPBearer(auto_error=False, description="MLTFARM_API_TOKEN")


def get_settings(request: Request) -> FarmSettings:
    return request.app.state.settings


def get_backend(request: Request) -> Backend:
    return request.app.state.backend


def get_storage(request: Request) -> Storage:
    return request.app.state.storage


def get_kernel(request: Request) -> Kernel:
    st = request.app.state
    if st.kernel is None:
        from mltfarm.services.settings import load_kernel

        st.kernel = load_kernel(st.settings.kernel_module)
    return st.kernel


def require_token(
    request: Request,
    cred: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> None:
    expected = request.app.state.settings.api_token or ""
    given = cred.credentials if cred is not None else ""
    if not expected or not given or not secrets.compare_digest(given.encode(), expected.encode()):
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            detail="missing or wrong bearer token",
            headers={"WWW-Authenticate": "Bearer"},
        )


SettingsDep = Annotated[FarmSettings, Depends(get_settings)]
BackendDep = Annotated[Backend, Depends(get_backend)]
StorageDep = Annotated[Storage, Depends(get_storage)]
