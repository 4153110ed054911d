"""A service's start-up settings (services.common.settings.load_settings): a bad TLS
file, a TLS half-configuration or a bad value ends the process with one line naming
the variable and the problem (SystemExit), never a traceback and never a secret's
value; Redis' password file goes into the URL."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

from services.common.settings import CommonSettings, load_settings
from services.gateway.settings import GatewaySettings

TOKEN = "unit-secret-token-0123456789abcdef"


def _openssl(*args: str) -> None:
    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed")
    subprocess.run(["openssl", *args], check=True, capture_output=True)


@pytest.fixture(scope="module")
def pems(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("pems")
    for n in ("a", "b"):
        _openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1",
                 "-subj", "/CN=localhost", "-keyout", str(d / f"{n}.key"),
                 "-out", str(d / f"{n}.crt"))
    _openssl("pkey", "-in", str(d / "a.key"), "-aes256", "-passout", "pass:xyz",
             "-out", str(d / "enc.key"))
    (d / "text.txt").write_text("not a certificate\n")
    (d / "damaged.crt").write_text("-----BEGIN CERTIFICATE-----\nZ2FyYmFnZQ==\n"
                                   "-----END CERTIFICATE-----\n")
    return {p.name: p for p in d.iterdir()}


def _exit_line(monkeypatch: pytest.MonkeyPatch, env: dict[str, str],
               cls: type[CommonSettings] = GatewaySettings) -> str:
    monkeypatch.setenv("BREATHVL_API_TOKEN", TOKEN)
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    with pytest.raises(SystemExit) as e:
        load_settings(cls, "gateway")
    line = str(e.value.code)
    assert "\n" not in line and line.startswith("gateway: ")
    assert TOKEN not in line
    return line


@pytest.mark.parametrize(("env", "expect"), [
    ({"BREATHVL_TLS_CERT": "a.crt"}, "BREATHVL_TLS_CERT is set but BREATHVL_TLS_KEY is not"),
    ({"BREATHVL_TLS_KEY": "a.key"}, "BREATHVL_TLS_KEY is set but BREATHVL_TLS_CERT is not"),
    ({"BREATHVL_TLS_CERT": "missing.crt", "BREATHVL_TLS_KEY": "a.key"},
     "BREATHVL_TLS_CERT=*missing.crt: cannot read the file: No such file or directory"),
    ({"BREATHVL_TLS_CERT": "a.crt", "BREATHVL_TLS_KEY": "missing.key"},
     "BREATHVL_TLS_KEY=*missing.key: cannot read the file"),
    ({"BREATHVL_TLS_CERT": "text.txt", "BREATHVL_TLS_KEY": "a.key"},
     "BREATHVL_TLS_CERT=*text.txt: not a PEM certificate"),
    ({"BREATHVL_TLS_CERT": "a.crt", "BREATHVL_TLS_KEY": "a.crt"},
     "BREATHVL_TLS_KEY=*a.crt: not a PEM private key"),
    ({"BREATHVL_TLS_CERT": "damaged.crt", "BREATHVL_TLS_KEY": "a.key"},
     "a PEM block is damaged"),
    ({"BREATHVL_TLS_CERT": "a.crt", "BREATHVL_TLS_KEY": "b.key"}, "do not match"),
    ({"BREATHVL_TLS_CERT": "a.crt", "BREATHVL_TLS_KEY": "enc.key"},
     "BREATHVL_TLS_KEY=*enc.key: the private key is encrypted"),
    ({"BREATHVL_INTERNAL_TLS": "true"},
     "BREATHVL_INTERNAL_TLS is on but BREATHVL_TLS_CA is not set"),
    ({"BREATHVL_INTERNAL_TLS": "true", "BREATHVL_TLS_CA": "text.txt"},
     "BREATHVL_TLS_CA=*text.txt: not a PEM CA certificate"),
    ({"BREATHVL_INTERNAL_TLS": "true", "BREATHVL_TLS_CA": "missing.crt"},
     "BREATHVL_TLS_CA=*missing.crt: cannot read the file"),
])
def test_a_bad_tls_setting_stops_start_up_with_one_line_naming_it(
        monkeypatch: pytest.MonkeyPatch, pems: dict[str, Path], env: dict[str, str],
        expect: str) -> None:
    folder = pems["a.crt"].parent
    line = _exit_line(monkeypatch, {k: str(folder / v) if k != "BREATHVL_INTERNAL_TLS"
                                    else v for k, v in env.items()})
    assert expect.replace("=*", f"={folder}/") in line, line  # * = the PEM folder


def test_good_tls_settings_start(monkeypatch: pytest.MonkeyPatch,
                                 pems: dict[str, Path]) -> None:
    monkeypatch.setenv("BREATHVL_API_TOKEN", TOKEN)
    monkeypatch.setenv("BREATHVL_TLS_CERT", str(pems["a.crt"]))
    monkeypatch.setenv("BREATHVL_TLS_KEY", str(pems["a.key"]))
    monkeypatch.setenv("BREATHVL_INTERNAL_TLS", "true")
    monkeypatch.setenv("BREATHVL_TLS_CA", str(pems["b.crt"]))
    s = load_settings(GatewaySettings, "gateway")
    assert s.tls_cert == pems["a.crt"] and s.internal_tls


def test_a_bad_value_is_one_line_without_any_input_value(
        monkeypatch: pytest.MonkeyPatch) -> None:
    line = _exit_line(monkeypatch, {"BREATHVL_MAX_SESSIONS": "many"})
    assert line.startswith("gateway: BREATHVL_MAX_SESSIONS: ")
    assert "many" not in line and "input" not in line


def test_an_unreadable_redis_password_file_is_one_line(
        monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    line = _exit_line(monkeypatch, {"BREATHVL_REDIS_PASSWORD_FILE": str(tmp_path / "no")})
    assert f"BREATHVL_REDIS_PASSWORD_FILE={tmp_path / 'no'}: cannot read the file" in line
    (tmp_path / "empty").write_text("\n")
    line = _exit_line(monkeypatch, {"BREATHVL_REDIS_PASSWORD_FILE": str(tmp_path / "empty")})
    assert "the file is empty" in line


def test_the_redis_password_file_replaces_the_urls_password(tmp_path: Path) -> None:
    (tmp_path / "pw").write_text("s3cret\n")
    s = CommonSettings(redis_url="redis://:old@127.0.0.1:6380/2",
                       redis_password_file=tmp_path / "pw")
    assert s.redis_url == "redis://:s3cret@127.0.0.1:6380/2"
    assert CommonSettings(redis_url="redis://127.0.0.1:6380/0").redis_url == \
        "redis://127.0.0.1:6380/0"
