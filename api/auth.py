"""Bearer-token access control: who may do what, checked by route dependencies.

The checks are `async def`: trivial, they run on the event loop instead of a thread hop.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

from fastapi import Depends, HTTPException, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from api.settings import Grant

bearer = HTTPBearer(auto_error=False)


@dataclass(frozen=True)
class Caller:
    role: str
    mission: str | None = None


async def caller(
    request: Request,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)],
) -> Caller:
    """The caller's grant; everyone is admin when no tokens are configured (loopback only)."""
    tokens: dict[str, Grant] = request.app.state.settings.tokens
    if not tokens:
        return Caller("admin")
    # map clients cannot set headers on tile requests: they may pass ?access_token=
    token = credentials.credentials if credentials else request.query_params.get("access_token")
    if not token:
        raise HTTPException(401, "missing bearer token", headers={"WWW-Authenticate": "Bearer"})
    grant = tokens.get(token)
    if grant is None:
        raise HTTPException(401, "unknown bearer token", headers={"WWW-Authenticate": "Bearer"})
    return Caller(grant.role, grant.mission)


CallerDep = Annotated[Caller, Depends(caller)]


async def require_admin(who: CallerDep) -> Caller:
    if who.role != "admin":
        raise HTTPException(403, f"this needs the admin role; the token's role is {who.role}")
    return who


async def require_reader(who: CallerDep) -> Caller:
    """Admin or analyst: reads of scenes, jobs and all missions."""
    if who.role not in ("admin", "analyst"):
        raise HTTPException(403, f"this needs the analyst or admin role, not {who.role}")
    return who


async def require_mission_reader(mission: str, who: CallerDep) -> Caller:
    """Admin, analyst, or the vehicle bound to this mission."""
    if who.role == "vehicle" and who.mission != mission:
        raise HTTPException(403, "a vehicle token reads only its own mission")
    return who


async def require_mission_writer(mission: str, who: CallerDep) -> Caller:
    """Admin, or the vehicle bound to this mission (samples)."""
    if who.role == "analyst":
        raise HTTPException(403, "an analyst token cannot push samples")
    if who.role == "vehicle" and who.mission != mission:
        raise HTTPException(403, "a vehicle token pushes samples to its own mission only")
    return who
