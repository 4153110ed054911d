"""Registration service settings (``BREATHVL_`` + field name in capitals)."""

from __future__ import annotations

from pydantic import Field

from breathvl.registration.options import DEFAULT_REGISTRATION
from services.common.settings import CommonSettings


class RegistrationSettings(CommonSettings):
    """Attributes:
        registration_port: gRPC port.
        map_cache_size: airway maps (with their BVH and renderers) kept in memory, LRU.
        render_width: default width of the registration depth grid, px.
        render_threads: threads per render call (a batch of poses is split over
            them; the same depth maps). 1: the stack's processes share the machine's
            cores, and a second render thread waited for a core the perception and
            vlm services held (``bench/stack_throughput.py``: registration p50 19.6 ms
            with 2 against 16.4 with 1, navigator, 2 cores). Raise it where
            registration has cores of its own.
        workers: concurrent requests.
    """

    registration_port: int = Field(default=50053, ge=0, le=65535)
    map_cache_size: int = Field(default=8, ge=1, le=1024)
    render_width: int = Field(default=DEFAULT_REGISTRATION.render_width, ge=8, le=256)
    render_threads: int = Field(default=1, ge=1, le=64)
    workers: int = Field(default=4, ge=1, le=64)
