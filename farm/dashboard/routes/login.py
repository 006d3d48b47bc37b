"""Login and logout: trading the printed token for the cookie that enables actions.

The login link (``/login?token=...``) is printed once at start; opening it stores the
token in an HttpOnly, SameSite=Strict cookie (see :mod:`farm.dashboard.auth` for why
that, plus the header on every POST, keeps other sites from acting for the operator).
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, HTTPException
from fastapi.responses import RedirectResponse

from farm.dashboard import auth
from farm.dashboard.state import DashboardDep

router = APIRouter()


@router.get("/login")
def login(dash: DashboardDep, token: str = "") -> Any:
    if not auth.matches(token, dash.token):
        raise HTTPException(403, "wrong or missing token")
    resp = RedirectResponse("/", status_code=303)
    resp.set_cookie(
        auth.COOKIE, dash.token, httponly=True, samesite="strict", path="/", max_age=30 * 86400
    )
    return resp


@router.get("/logout")
def logout() -> Any:
    resp = RedirectResponse("/", status_code=303)
    resp.delete_cookie(auth.COOKIE, path="/")
    return resp
