"""Perception service settings (``BREATHVL_`` + field name in capitals)."""

from __future__ import annotations

from pydantic import Field

from breathvl.perception.providers import parse_providers
from services.common.settings import CommonSettings


class PerceptionSettings(CommonSettings):
    """Attributes:
        perception_port: gRPC port.
        depth_backend: ``auto`` (the default: ``onnx`` when ``depth_model`` is set,
            else ``shading``), ``shading`` (no weights) or ``onnx`` (``depth_model``,
            or the shipped model when unset).
        depth_model: ONNX depth model file (its model card beside it), or
            ``shipped``; unset = none.
        landmark_model: optional ONNX landmark model file, or ``shipped``; unset =
            none (lumens only).
        onnx_providers: comma-separated onnxruntime execution providers
            (e.g. ``CUDAExecutionProvider,CPUExecutionProvider``); empty = CPU.
        workers: concurrent requests.
    """

    perception_port: int = Field(default=50052, ge=0, le=65535)
    depth_backend: str = "auto"
    depth_model: str | None = None
    landmark_model: str | None = None
    onnx_providers: str = ""
    workers: int = Field(default=4, ge=1, le=64)

    def providers(self) -> list[str] | None:
        """``onnx_providers`` as a list (None = CPU, when it names none)."""
        return parse_providers(self.onnx_providers, blank_is_default=True)
