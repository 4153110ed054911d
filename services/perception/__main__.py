"""``python -m services.perception``: the perception gRPC service."""

from __future__ import annotations

from services.common.runner import run_service
from services.common.settings import load_settings
from services.perception.server import serve
from services.perception.settings import PerceptionSettings


def main() -> None:
    settings = load_settings(PerceptionSettings, "perception")
    run_service("perception", settings, serve, depth_backend=settings.depth_backend,
                landmark_model=bool(settings.landmark_model))


if __name__ == "__main__":
    main()
