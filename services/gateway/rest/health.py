"""``/healthz``, ``/readyz`` and ``/metrics``: no token (they say nothing about patients)."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import redis
from fastapi import APIRouter, Response
from fastapi.responses import JSONResponse
from prometheus_client import CONTENT_TYPE_LATEST, Gauge, generate_latest
from pydantic import BaseModel, Field
from rq.registry import StartedJobRegistry

from services.gateway.readiness import check_ready, describe_semantic, is_ready
from services.gateway.rest.deps import SERVICE, State

router = APIRouter(tags=["health"])

JOBS_QUEUED = Gauge("breathvl_jobs_queued", "QA jobs waiting for a worker", ["service"])
JOBS_RUNNING = Gauge("breathvl_jobs_running", "QA jobs being tracked by a worker", ["service"])


class Alive(BaseModel):
    status: str = "alive"


class Ready(BaseModel):
    status: str = Field(description="ready or not ready (redis, perception, registration "
                        "and vlm: what the Track stream and the map routes need)")
    checks: dict[str, str] = Field(description="redis, perception, registration, vlm: "
                                   "ok or the reason")
    jobs: str = Field(description="ok when a live worker can run QA jobs, else "
                      "'unavailable: <why>' (jobs are accepted and wait); does not "
                      "change status")
    semantic: dict[str, str] = Field(
        default_factory=dict,
        description="which semantic backend answers: backend (atlas, openai) and for "
                    "openai model, base_url, prompt and model_server (ok, or why the "
                    "model server does not answer for the model); error when the vlm "
                    "service does not answer; does not change status")


@router.get("/healthz", response_model=Alive, summary="The process answers")
async def healthz() -> Alive:
    return Alive()


@router.get("/readyz", response_model=Ready,
            summary="Redis and every internal service answer; whether QA jobs can run",
            responses={503: {"model": Ready, "description": "a dependency does not answer"}})
def readyz(state: State) -> JSONResponse:
    settings = state.settings
    with ThreadPoolExecutor(max_workers=2) as pool:
        semantic = pool.submit(describe_semantic, settings.vlm_target,
                               tls=settings.internal_tls, ca=settings.tls_ca)
        checks = check_ready(settings, jobs=True)
    jobs = checks.pop("jobs")
    ready = is_ready(checks)
    body = Ready(status="ready" if ready else "not ready", checks=checks, jobs=jobs,
                 semantic=semantic.result())
    return JSONResponse(body.model_dump(), status_code=200 if ready else 503)


@router.get("/metrics", response_class=Response, summary="Prometheus metrics",
            responses={200: {"content": {CONTENT_TYPE_LATEST: {}}}})
def metrics(state: State) -> Response:
    try:  # best effort: the metrics are served also while Redis is down
        JOBS_QUEUED.labels(service=SERVICE).set(state.queue.count)
        JOBS_RUNNING.labels(service=SERVICE).set(
            StartedJobRegistry(queue=state.queue).count)
    except redis.RedisError:
        pass
    return Response(generate_latest(), media_type=CONTENT_TYPE_LATEST)
