"""``python -m services.registration``: the registration gRPC service."""

from __future__ import annotations

from services.common.runner import run_service
from services.common.settings import load_settings
from services.registration.server import serve
from services.registration.settings import RegistrationSettings


def main() -> None:
    settings = load_settings(RegistrationSettings, "registration")
    run_service("registration", settings, serve, map_cache_size=settings.map_cache_size)


if __name__ == "__main__":
    main()
