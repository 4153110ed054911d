"""The REST API's error bodies as OpenAPI models, and the error responses the routes
declare with them (the handlers that produce these bodies are in ``app.py``).

Every 4xx and 5xx answers JSON ``{"detail": ...}``: a one-line message, except a 422
whose ``detail`` is an airway map's ``{message, problems}`` or FastAPI's list of
``{loc, msg, type}`` for a missing or malformed field.
"""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, Field


class Problem(BaseModel):
    detail: str = Field(description="what is wrong, in one line")


class MapProblems(BaseModel):
    message: str = Field(description="one line: the map is invalid, nothing was stored")
    problems: list[str] = Field(description="every problem found, one line each")


class FieldProblem(BaseModel):
    """One missing or malformed field or parameter (FastAPI's validation error)."""

    loc: list[str | int] = Field(description="where: body, query or path, then the name")
    msg: str
    type: str


class Rejected(BaseModel):
    detail: str | MapProblems | list[FieldProblem] = Field(
        description="a message, an airway map's problems, or the fields at fault")


def problem(description: str) -> dict[str, Any]:
    return {"model": Problem, "description": description}


def rejected(description: str) -> dict[str, Any]:
    return {"model": Rejected, "description": description}


BAD_MULTIPART = problem("the multipart body cannot be parsed")
TOO_LARGE = problem("upload larger than BREATHVL_MAX_UPLOAD_MB")
STORE_DOWN = problem("the map and job store (Redis) does not answer; try again later")
