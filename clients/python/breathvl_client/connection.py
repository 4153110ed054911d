"""Where the gateway is, which token to send, and whether to speak TLS.

Defaults, first match wins:

* gRPC target: ``--gateway`` > ``$BREATHVL_GATEWAY`` > ``127.0.0.1:$BREATHVL_GRPC_PORT``
  (the port ``make up`` gives the gateway) > ``127.0.0.1:50051``;
* REST base URL: ``--rest`` > ``$BREATHVL_REST`` >
  ``http://127.0.0.1:$BREATHVL_REST_PORT`` > ``http://127.0.0.1:8080``;
* API token: ``--token`` > ``$BREATHVL_API_TOKEN`` > the file named by
  ``$BREATHVL_API_TOKEN_FILE`` > ``out/stack/api-token`` (what ``make up`` writes) in
  the working directory or the nearest of its parents that has one (a case folder
  inside the checkout) > that file in the checkout this client runs from (``make
  setup``'s editable install), when it exists;
* TLS: off, unless ``--tls`` (system roots) or ``--tls-ca FILE`` (that CA), for both
  gRPC and REST; with TLS an ``http://`` REST URL becomes ``https://``.
"""

from __future__ import annotations

import os
import ssl
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import grpc

from breathvl_client.errors import UsageError

DEFAULT_GATEWAY = "127.0.0.1:50051"
DEFAULT_REST = "http://127.0.0.1:8080"
DEFAULT_TOKEN_FILE = Path("out/stack/api-token")
"""Where ``make up`` (scripts/stack.py) writes the API token, relative to the checkout."""
MAX_MESSAGE_BYTES = 16 * 1024 * 1024
"""Largest gRPC message either way (the gateway's limit: a raw 1920×1080 frame fits)."""


@dataclass(frozen=True)
class Tls:
    """TLS settings for both transports.

    Attributes:
        enabled: speak TLS.
        ca: PEM file of the CA that signed the gateway's certificate; None = the
            system's roots.
    """

    enabled: bool = False
    ca: Path | None = None

    @staticmethod
    def from_options(tls: bool, ca: Path | None) -> Tls:
        if ca is not None and not Path(ca).is_file():
            raise UsageError(f"--tls-ca {ca}: no such file")
        return Tls(enabled=tls or ca is not None, ca=ca)


def _port(env: Mapping[str, str], var: str, default: int) -> int:
    raw = env.get(var) or ""
    if not raw:
        return default
    if not raw.isdigit() or not 0 < int(raw) < 65536:
        raise UsageError(f"{var}={raw!r} is not a port number")
    return int(raw)


def default_gateway(env: Mapping[str, str] = os.environ) -> str:
    return env.get("BREATHVL_GATEWAY") or \
        f"127.0.0.1:{_port(env, 'BREATHVL_GRPC_PORT', 50051)}"


def default_rest(env: Mapping[str, str] = os.environ) -> str:
    return env.get("BREATHVL_REST") or \
        f"http://127.0.0.1:{_port(env, 'BREATHVL_REST_PORT', 8080)}"


def _checkout() -> Path | None:
    """The repository this client runs from (an editable install: ``make setup``),
    None when it is installed elsewhere."""
    root = Path(__file__).resolve().parents[3]
    return root if (root / "scripts" / "stack.py").is_file() else None


def token_file_candidates(cwd: Path | None = None, checkout: Path | None = None
                          ) -> list[Path]:
    """Where the default token file is looked for, in order: ``out/stack/api-token``
    under ``cwd`` (default the working directory) and each of its parents, then under
    ``checkout`` (default :func:`_checkout`)."""
    here = (cwd or Path.cwd()).resolve()
    found = [d / DEFAULT_TOKEN_FILE for d in (here, *here.parents)]
    repo = checkout if checkout is not None else _checkout()
    if repo is not None and repo.resolve() / DEFAULT_TOKEN_FILE not in found:
        found.append(repo.resolve() / DEFAULT_TOKEN_FILE)
    return found


def resolve_token(explicit: str | None, env: Mapping[str, str] = os.environ,
                  default_files: list[Path] | None = None) -> str:
    """The API token to send (see the module docstring for the order);
    ``default_files`` replaces :func:`token_file_candidates`.

    Raises UsageError when there is none (saying where it looked) or a token file
    cannot be read.
    """
    if explicit:
        return explicit.strip()
    if env.get("BREATHVL_API_TOKEN"):
        return env["BREATHVL_API_TOKEN"].strip()
    named = env.get("BREATHVL_API_TOKEN_FILE")
    candidates = default_files if default_files is not None else token_file_candidates()
    path = Path(named) if named else next((c for c in candidates if c.is_file()), None)
    if path is not None:
        try:
            token = path.read_text().strip()
        except OSError as e:
            raise UsageError(f"cannot read the API token file {path}"
                             + (" ($BREATHVL_API_TOKEN_FILE)" if named else "")
                             + f": {e.strerror}") from None
        if token:
            return token
        raise UsageError(f"the API token file {path} is empty")
    raise UsageError("no API token: --token, $BREATHVL_API_TOKEN and "
                     "$BREATHVL_API_TOKEN_FILE are not set and no token file was found "
                     f"(looked for {_describe(candidates)}); pass or set one of them, or "
                     f"start the stack with `make up` (it writes {DEFAULT_TOKEN_FILE} in the "
                     "checkout)")


def _describe(candidates: list[Path]) -> str:
    """The token files looked at, a folder and its parents said once."""
    if not candidates:
        return "nothing"

    def base(c: Path) -> Path:
        return c.parents[len(DEFAULT_TOKEN_FILE.parts) - 1]

    chain = 1
    while chain < len(candidates) and base(candidates[chain]) == base(candidates[chain - 1]).parent:
        chain += 1
    first = str(candidates[0]) if chain == 1 else \
        f"{DEFAULT_TOKEN_FILE} in {base(candidates[0])} and each of its parents"
    return ", ".join([first, *(str(c) for c in candidates[chain:])])


def auth_metadata(token: str) -> list[tuple[str, str]]:
    """gRPC call metadata carrying the bearer token."""
    return [("authorization", f"Bearer {token}")]


def grpc_channel(target: str, tls: Tls) -> grpc.Channel:
    """A channel to the gateway's gRPC port (``host:port``)."""
    options = [("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
               ("grpc.max_send_message_length", MAX_MESSAGE_BYTES)]
    if tls.enabled:
        roots = Path(tls.ca).read_bytes() if tls.ca is not None else None
        return grpc.secure_channel(target, grpc.ssl_channel_credentials(roots), options=options)
    return grpc.insecure_channel(target, options=options)


def rest_base_url(url: str, tls: Tls) -> str:
    """The REST base URL without a trailing slash; ``https`` when TLS is on."""
    url = url.rstrip("/")
    if "://" not in url:
        url = f"{'https' if tls.enabled else 'http'}://{url}"
    if tls.enabled and url.startswith("http://"):
        url = "https://" + url[len("http://"):]
    return url


def rest_verify(tls: Tls) -> bool | ssl.SSLContext:
    """What httpx should verify the REST server's certificate against."""
    if tls.ca is not None:
        return ssl.create_default_context(cafile=str(tls.ca))
    return True
