"""``python -m services.gateway``: the ``Tracker`` gRPC server and the REST API.

The gRPC server runs in background threads; uvicorn serves the FastAPI app in the
main thread and handles SIGTERM; when uvicorn returns, the open ``Track`` sessions
are drained (checkpointed, their clients told to resume) and the gRPC server is
stopped.
"""

from __future__ import annotations

import signal
from types import FrameType

import redis
import uvicorn

from breathvl.thread_pools import limit_thread_pools
from breathvl_wire.v1 import tracking_pb2
from services.common.auth import BearerTokenInterceptor, MissingToken, load_token
from services.common.grpc_server import Server, start_server
from services.common.logs import configure_logging
from services.common.maps import MapStore
from services.common.settings import ConfigError, load_settings
from services.gateway.checkpoints import CheckpointStore
from services.gateway.recordings import MIB, RecordingQuota, recordings_root
from services.gateway.session import Downstream
from services.gateway.settings import GatewaySettings
from services.gateway.track import TrackerServicer, add_tracker_to_server
from services.gateway.viewer.publisher import ViewerPublisher


def serve_grpc(settings: GatewaySettings, token: str
               ) -> tuple[Server, Downstream, TrackerServicer]:
    client = redis.Redis.from_url(settings.redis_url, socket_timeout=5.0)
    # the live viewer's events: a slow Redis drops them, never holds a frame
    viewer = ViewerPublisher(redis.Redis.from_url(settings.redis_url, socket_timeout=1.0,
                                                  socket_connect_timeout=1.0),
                             settings.viewer_frame_fps)
    store = MapStore(client)
    downstream = Downstream(settings, store)
    servicer = TrackerServicer(downstream, settings.max_sessions, settings.open_timeout_s,
                               checkpoints=CheckpointStore(client, settings.checkpoint_ttl_s),
                               checkpoint_every=settings.checkpoint_every_frames,
                               recordings=RecordingQuota(
                                   recordings_root(settings.data_dir),
                                   int(settings.recording_quota_mb * MIB)),
                               viewer=viewer)
    server = start_server(
        settings.bind, settings.grpc_port,
        lambda s: add_tracker_to_server(servicer, s),  # malformed requests: FrameError
        [tracking_pb2.DESCRIPTOR.services_by_name["Tracker"].full_name],
        # one thread per open stream plus its reader, and health checks
        max_workers=2 * settings.max_sessions + 4,
        interceptors=[BearerTokenInterceptor(token)],
        tls_cert=settings.tls_cert, tls_key=settings.tls_key)
    return server, downstream, servicer


def _drain_follows(signum: int, frame: FrameType | None) -> None:
    """The handler of the signal uvicorn raises again after its shutdown: nothing to
    do, :func:`main` drains the sessions next."""


def main() -> None:
    settings = load_settings(GatewaySettings, "gateway")
    log = configure_logging("gateway", settings.log_level)
    limit_thread_pools(settings.blas_threads, settings.opencv_threads)
    try:
        token = load_token(settings.api_token, settings.api_token_file)
    except MissingToken as e:
        log.error("refusing to start", extra={"reason": str(e)})
        raise SystemExit(f"gateway: {e}") from None
    from services.gateway.rest.app import create_app

    try:
        app = create_app(settings)
    except ConfigError as e:
        log.error("refusing to start", extra={"reason": str(e)})
        raise SystemExit(f"gateway: {e}") from None
    server, downstream, servicer = serve_grpc(settings, token)
    log.info("serving", extra={"grpc_port": server.port, "rest_port": settings.rest_port,
                               "tls": settings.tls_cert is not None})
    # uvicorn handles SIGTERM/SIGINT while it serves, then restores these handlers and
    # raises the signal again: with the default handlers the process would die there,
    # before the drain below
    signal.signal(signal.SIGTERM, _drain_follows)
    signal.signal(signal.SIGINT, _drain_follows)
    try:
        uvicorn.run(app, host=settings.bind, port=settings.rest_port, log_config=None,
                    access_log=False,  # access lines hold paths, paths hold patient ids
                    ssl_certfile=str(settings.tls_cert) if settings.tls_cert else None,
                    ssl_keyfile=str(settings.tls_key) if settings.tls_key else None)
    finally:
        # SIGTERM: every open session checkpoints and its client is told to resume
        left = servicer.drain(settings.drain_timeout_s)
        if left:
            log.warning("sessions still open after the drain", extra={"sessions": left})
        server.stop()
        if servicer.viewer is not None:
            servicer.viewer.close()
        downstream.close()
        log.info("stopped")


if __name__ == "__main__":
    main()
