"""``python -m services.vlm``: the semantic (vlm) gRPC service."""

from __future__ import annotations

from services.common.runner import run_service
from services.common.settings import load_settings
from services.vlm.server import serve
from services.vlm.settings import VlmSettings


def main() -> None:
    settings = load_settings(VlmSettings, "vlm")
    run_service("vlm", settings, serve, backend=settings.semantic_backend)


if __name__ == "__main__":
    main()
