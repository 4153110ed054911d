"""How the ``openai`` backend reaches its model server: the ``BREATHVL_VLM_*`` settings.

:class:`OpenAISettings` is the one reader of these variables (pydantic-settings,
``BREATHVL_`` + the field name in capitals, the default and bounds of every field).
The vlm service's settings inherit it; ``breathvl track --backend openai`` and
``breathvl vqa eval`` read it through :meth:`OpenAIConfig.resolve`, with the command
line's options over the environment. :meth:`OpenAISettings.openai_config` checks
what a client needs (a base URL and a model, a readable key file) and gives the
:class:`OpenAIConfig` that :class:`~breathvl.semantic.openai.client.OpenAIClient`
runs with. The API key is never logged nor shown in a repr.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit, urlunsplit

from pydantic import Field, SecretStr, ValidationError
from pydantic_settings import BaseSettings, SettingsConfigDict

from breathvl.errors import BackendUnavailable
from breathvl.semantic.answer import MODEL_JPEG_QUALITY

_PREFIX = "vlm_"
"""The settings' fields are ``vlm_`` + the option name (``BREATHVL_VLM_TIMEOUT_S`` is
the option ``timeout_s``)."""


class OpenAISettings(BaseSettings):
    """The ``openai`` backend's settings (``BREATHVL_`` + field name in capitals).

    Attributes:
        vlm_base_url: the server's OpenAI API root, ``http://HOST:PORT/v1``; requests
            go to ``{base_url}/chat/completions``.
        vlm_model: the served model name (``GET {base_url}/models`` lists it).
        vlm_api_key, vlm_api_key_file: sent as ``Authorization: Bearer`` (the file
            wins; neither = no header); never logged.
        vlm_timeout_s: deadline of one frame's request, retries included, s.
        vlm_connect_timeout_s: longest wait for a TCP (and TLS) connection, s.
        vlm_max_retries: further attempts after a connection error or HTTP 429 / 503.
        vlm_backoff_s: first retry delay, doubled each retry (unless ``Retry-After``), s.
        vlm_max_tokens: most tokens the model may generate per answer.
        vlm_breaker_failures: consecutive server failures that open the circuit
            breaker (frames are then rejected without a request).
        vlm_breaker_cooldown_s: how long it stays open before one probe request, s.
        vlm_jpeg_quality: JPEG quality of the 448×448 image (1-100).
        vlm_logprobs: ask for logprobs (the confidence; see :mod:`breathvl.semantic.openai`).
        vlm_prompt_file: the prompt file; unset = the packaged ``brea-vl-v1.json``.
    """

    model_config = SettingsConfigDict(env_prefix="BREATHVL_", extra="ignore")

    vlm_base_url: str | None = None
    vlm_model: str | None = None
    vlm_api_key: SecretStr | None = None
    vlm_api_key_file: Path | None = None
    vlm_timeout_s: float = Field(default=5.0, gt=0)
    vlm_connect_timeout_s: float = Field(default=2.0, gt=0)
    vlm_max_retries: int = Field(default=2, ge=0, le=10)
    vlm_backoff_s: float = Field(default=0.2, ge=0)
    vlm_max_tokens: int = Field(default=512, ge=16, le=8192)
    vlm_breaker_failures: int = Field(default=3, ge=1, le=1000)
    vlm_breaker_cooldown_s: float = Field(default=30.0, ge=0)
    vlm_jpeg_quality: int = Field(default=MODEL_JPEG_QUALITY, ge=1, le=100)
    vlm_logprobs: bool = True
    vlm_prompt_file: Path | None = None

    def openai_config(self) -> OpenAIConfig:
        """The checked configuration of a client.

        Raises:
            BackendUnavailable: no base URL or model, an unreadable or empty key
                file, a base URL that is not http(s).
        """
        key: str | None = None
        if self.vlm_api_key_file is not None:
            key = _read_key_file(self.vlm_api_key_file)
        elif self.vlm_api_key is not None and self.vlm_api_key.get_secret_value():
            key = self.vlm_api_key.get_secret_value()
        missing = [f"BREATHVL_{n.upper()}" for n in ("vlm_base_url", "vlm_model")
                   if not getattr(self, n)]
        if missing:
            raise BackendUnavailable(
                "the 'openai' semantic backend needs an OpenAI-compatible model server: set "
                f"{' and '.join(missing)} (e.g. BREATHVL_VLM_BASE_URL=http://127.0.0.1:8000/v1 "
                "and BREATHVL_VLM_MODEL=the name GET /v1/models lists), or give "
                "--base-url / --model")
        base_url, model = str(self.vlm_base_url), str(self.vlm_model)
        url = urlsplit(base_url)
        if url.scheme not in ("http", "https") or not url.netloc:
            raise BackendUnavailable(
                f"BREATHVL_VLM_BASE_URL must be an http(s) URL such as "
                f"http://127.0.0.1:8000/v1, got {redact_url(base_url)!r}")
        return OpenAIConfig(
            base_url=base_url.rstrip("/"), model=model, api_key=key,
            timeout_s=self.vlm_timeout_s, connect_timeout_s=self.vlm_connect_timeout_s,
            max_retries=self.vlm_max_retries, backoff_s=self.vlm_backoff_s,
            breaker_failures=self.vlm_breaker_failures,
            breaker_cooldown_s=self.vlm_breaker_cooldown_s, max_tokens=self.vlm_max_tokens,
            jpeg_quality=self.vlm_jpeg_quality, logprobs=self.vlm_logprobs,
            prompt_file=self.vlm_prompt_file)


OPTIONS = tuple(sorted(name.removeprefix(_PREFIX) for name in OpenAISettings.model_fields))
"""The option names :meth:`OpenAIConfig.resolve` takes (the settings' fields without
their ``vlm_`` prefix)."""


@dataclass(frozen=True)
class OpenAIConfig:
    """What an :class:`~breathvl.semantic.openai.client.OpenAIClient` runs with: the
    values of :class:`OpenAISettings` (see it for the meaning and units of each),
    checked, with the base URL's trailing ``/`` removed and the key file read. Made
    by :meth:`OpenAISettings.openai_config` or :meth:`resolve`, never with defaults
    of its own.

    Attributes:
        api_key: ``None`` = no ``Authorization`` header. Not in repr.
        prompt_file: ``None`` = the packaged default.
    """

    base_url: str
    model: str
    api_key: str | None = field(repr=False)
    timeout_s: float
    connect_timeout_s: float
    max_retries: int
    backoff_s: float
    breaker_failures: int
    breaker_cooldown_s: float
    max_tokens: int
    jpeg_quality: int
    logprobs: bool
    prompt_file: Path | None

    @property
    def chat_url(self) -> str:
        return f"{self.base_url}/chat/completions"

    @staticmethod
    def resolve(options: Mapping[str, Any] | None = None) -> OpenAIConfig:
        """The configuration from explicit ``options`` (:data:`OPTIONS`; ``None``
        values count as not given) over the ``BREATHVL_VLM_*`` environment.

        Raises:
            BackendUnavailable: an unknown option, no base URL or model, a variable
                that does not parse, an unreadable key file, a value out of range.
        """
        opts = {k: v for k, v in (options or {}).items() if v is not None}
        if unknown := set(opts) - set(OPTIONS):
            raise BackendUnavailable(f"unknown openai backend options {sorted(unknown)}; "
                                     f"known: {sorted(OPTIONS)}")
        try:
            settings = OpenAISettings(**{_PREFIX + k: v for k, v in opts.items()})
        except ValidationError as e:
            raise _unusable(e) from None
        return settings.openai_config()


_NUMBER_ERRORS = frozenset({"float_parsing", "float_type", "int_parsing", "int_type"})
_BOOL_ERRORS = frozenset({"bool_parsing", "bool_type"})
_RANGE_ERRORS = frozenset({"greater_than", "greater_than_equal", "less_than",
                           "less_than_equal"})


def _unusable(e: ValidationError) -> BackendUnavailable:
    """One line for the first value that does not parse, else for every value out of
    range (the input of the API key is never shown)."""
    errors = e.errors()
    for err in errors:
        name = str(err["loc"][0]) if err["loc"] else ""
        var = f"BREATHVL_{name.upper()}"
        if err["type"] in _NUMBER_ERRORS:
            return BackendUnavailable(f"{var} must be a number, got {err['input']!r}")
        if err["type"] in _BOOL_ERRORS:
            return BackendUnavailable(f"{var} must be true or false, got {err['input']!r}")
    bounds = [err for err in errors if err["type"] in _RANGE_ERRORS and err["loc"]]
    if len(bounds) == len(errors):
        return BackendUnavailable("openai backend settings out of range: " + ", ".join(
            f"{str(err['loc'][0]).removeprefix(_PREFIX)}={_value(err)!r}" for err in bounds))
    return BackendUnavailable("openai backend settings: " + "; ".join(
        f"BREATHVL_{'.'.join(str(p) for p in err['loc']).upper()}: {err['msg']}"
        for err in errors))


def _value(err: Any) -> Any:
    """The value of a field out of range, as parsed (an environment variable's text
    made the field's number type again)."""
    value = err["input"]
    kind = OpenAISettings.model_fields[str(err["loc"][0])].annotation
    if isinstance(value, str) and kind in (int, float):
        return kind(value)
    return value


def _read_key_file(path: Path) -> str:
    try:
        key = path.read_text(encoding="utf-8").strip()
    except (OSError, UnicodeDecodeError) as e:
        raise BackendUnavailable(f"cannot read the API key file {path}: "
                                 f"{type(e).__name__}") from None
    if not key:
        raise BackendUnavailable(f"the API key file {path} is empty")
    return key


def redact_url(url: str) -> str:
    """``url`` without a user name or password (for messages and logs)."""
    try:
        parts = urlsplit(url)
    except ValueError:
        return "<unparseable URL>"
    if parts.username is None and parts.password is None:
        return url
    host = parts.hostname or ""
    if parts.port is not None:
        host = f"{host}:{parts.port}"
    return urlunsplit((parts.scheme, f"***@{host}", parts.path, parts.query, parts.fragment))
