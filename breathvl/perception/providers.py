"""Onnxruntime execution providers given as text: ``--providers`` on the command
line, ``BREATHVL_ONNX_PROVIDERS`` in the perception service.

Only parsing lives here (no onnxruntime import, so settings can use it cheaply);
:func:`breathvl.perception.onnx_models.create_session` checks that the providers
exist.
"""

from __future__ import annotations

from breathvl.errors import BreathVLError


def parse_providers(text: str | None, *, blank_is_default: bool = False) -> list[str] | None:
    """``"CUDAExecutionProvider, CPUExecutionProvider"`` -> the names in priority order.

    Args:
        text: comma-separated provider names; whitespace around a name and empty
            items are dropped. None = the default providers (None is returned).
        blank_is_default: what text without any name (``""``, ``" , "``) means:
            the default providers (None) when true, else an error.
    Returns:
        The names, or None for onnxruntime's default (CPU, see
        :data:`breathvl.perception.onnx_models.DEFAULT_PROVIDERS`).
    Raises:
        BreathVLError: no name in ``text`` and ``blank_is_default`` false.
    """
    if text is None:
        return None
    names = [p.strip() for p in text.split(",") if p.strip()]
    if names:
        return names
    if blank_is_default:
        return None
    raise BreathVLError("--providers needs at least one provider name, e.g. "
                        "CPUExecutionProvider")
