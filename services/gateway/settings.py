"""Gateway settings (``BREATHVL_`` + field name in capitals)."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field

from services.common.settings import JobSettings


class GatewaySettings(JobSettings):
    """The gateway's fields; ``data_dir`` and ``job_ttl_s`` are :class:`JobSettings`'.

    Attributes:
        grpc_port: the ``Tracker`` gRPC port.
        rest_port: the REST API (``/v1/...``, ``/docs``, ``/healthz``, ``/readyz``,
            ``/metrics``).
        api_token, api_token_file: the bearer token clients must send (the file wins).
        perception_target, registration_target, vlm_target: ``host:port`` of the
            internal services.
        stages: where a session's perception and registration run: ``remote``
            (the default: the perception and registration services, the path that
            scales out) or ``local`` (inside the gateway, no such services needed:
            the same poses, :mod:`services.gateway.local_stages`).
        depth_backend, depth_model, landmark_model, onnx_providers: with ``stages``
            ``local``, the perception service's settings of the same names.
        render_threads: with ``stages`` ``local``, the registration service's
            setting of the same name (threads per render call).
        stage_timeout_s: deadline of one perception or registration call.
        semantic_timeout_s: deadline of one semantic proposal call.
        max_sessions: concurrent ``Track`` streams.
        open_timeout_s: a ``Track`` stream whose OpenSession has not arrived this long
            after the call started is cancelled, so that idle connections cannot hold
            the session slots, s.
        max_pending_frames: default per-session back-pressure bound.
        max_upload_mb: largest REST upload (video or mesh), MB.
        job_timeout_s: a job running longer is failed (the worker's RQ work horse is
            killed), s.
        checkpoint_every_frames: a ``Track`` session's state is checkpointed to Redis
            every this many tracked frames (and when its stream ends abnormally), so
            that a client can resume it on this or another gateway.
        checkpoint_ttl_s: a checkpoint nobody resumes or renews is deleted this long
            after its last write, s.
        drain_timeout_s: on shutdown, how long the gateway waits for its open
            sessions to checkpoint and end (each told to resume elsewhere), s.
        recording_quota_mb: the recordings under ``{data_dir}/recordings`` take at
            most this much disk together, MiB; a recording that reaches it stops
            (tracking goes on).
        viewer_frame_fps: the live viewer (``/viewer``) gets a watched session's frame
            thumbnails at most this often, per s (0 = no thumbnails); poses are
            published every frame.
        viewer_render_fps: a viewer page renders the virtual view of its session at
            most this often, per s (0 = no virtual view).
        viewer_cookie_key_file: a file holding the secret that signs the viewer's
            login cookie; replicas behind one address need the same file. Unset: a
            random key per process (a restart logs the viewers out).
        viewer_login_s: how long a viewer login lasts, s.
    """

    grpc_port: int = Field(default=50051, ge=0, le=65535)
    rest_port: int = Field(default=8080, ge=0, le=65535)
    api_token: str | None = None
    api_token_file: Path | None = None
    perception_target: str = "127.0.0.1:50052"
    registration_target: str = "127.0.0.1:50053"
    vlm_target: str = "127.0.0.1:50054"
    stages: Literal["remote", "local"] = "remote"
    depth_backend: str = "auto"
    depth_model: str | None = None
    landmark_model: str | None = None
    onnx_providers: str = ""
    render_threads: int = Field(default=1, ge=1, le=64)
    stage_timeout_s: float = Field(default=5.0, gt=0)
    semantic_timeout_s: float = Field(default=10.0, gt=0)
    max_sessions: int = Field(default=8, ge=1, le=256)
    open_timeout_s: float = Field(default=10.0, gt=0, le=3600)
    max_pending_frames: int = Field(default=4, ge=1, le=256)
    max_upload_mb: int = Field(default=512, ge=1, le=16384)
    job_timeout_s: int = Field(default=3600, ge=10)
    checkpoint_every_frames: int = Field(default=5, ge=1, le=10000)
    checkpoint_ttl_s: int = Field(default=900, ge=1, le=7 * 24 * 3600)
    drain_timeout_s: float = Field(default=5.0, ge=0, le=600)
    recording_quota_mb: float = Field(default=10240.0, gt=0)
    viewer_frame_fps: float = Field(default=5.0, ge=0, le=30)
    viewer_render_fps: float = Field(default=5.0, ge=0, le=30)
    viewer_cookie_key_file: Path | None = None
    viewer_login_s: int = Field(default=12 * 3600, ge=60, le=30 * 24 * 3600)
