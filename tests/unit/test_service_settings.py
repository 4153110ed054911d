"""Every setting is an environment variable documented in the configuration table
(docs/configuration.md), and the settings refuse bad values with the variable's name."""

from __future__ import annotations

from pathlib import Path

import pytest
from pydantic import ValidationError

from services.common.settings import CommonSettings, JobSettings
from services.gateway.settings import GatewaySettings
from services.perception.settings import PerceptionSettings
from services.registration.settings import RegistrationSettings
from services.vlm.settings import VlmSettings
from services.worker.settings import WorkerSettings

REPO = Path(__file__).resolve().parents[2]
ALL = (CommonSettings, JobSettings, GatewaySettings, PerceptionSettings, RegistrationSettings,
       VlmSettings, WorkerSettings)


def test_every_setting_is_in_the_configuration_table() -> None:
    table = (REPO / "docs" / "configuration.md").read_text()
    missing = [f"BREATHVL_{name.upper()}" for cls in ALL for name in cls.model_fields
               if f"`BREATHVL_{name.upper()}`" not in table]
    assert not missing, f"document in docs/configuration.md's table: {missing}"


def test_settings_come_from_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("BREATHVL_GRPC_PORT", "6000")
    monkeypatch.setenv("BREATHVL_VLM_TARGET", "vlm:50054")
    s = GatewaySettings()
    assert s.grpc_port == 6000 and s.vlm_target == "vlm:50054"
    monkeypatch.setenv("BREATHVL_MAP_CACHE_SIZE", "0")
    with pytest.raises(ValidationError, match="map_cache_size"):
        RegistrationSettings()
    monkeypatch.setenv("BREATHVL_ONNX_PROVIDERS", "CUDAExecutionProvider, CPUExecutionProvider")
    assert PerceptionSettings().providers() == ["CUDAExecutionProvider", "CPUExecutionProvider"]


def test_the_worker_reads_the_job_settings_the_gateway_writes_with(
        monkeypatch: pytest.MonkeyPatch) -> None:
    w = WorkerSettings()
    assert (w.data_dir, w.job_ttl_s, w.redis_url) == (Path("out/stack/data"), 604800,
                                                     "redis://127.0.0.1:6379/0")
    monkeypatch.setenv("BREATHVL_DATA_DIR", "/srv/jobs")
    monkeypatch.setenv("BREATHVL_JOB_TTL_S", "120")
    monkeypatch.setenv("BREATHVL_GRPC_PORT", "not a port")  # the gateway's, not read
    w = WorkerSettings()
    assert (w.data_dir, w.job_ttl_s) == (Path("/srv/jobs"), 120)
    monkeypatch.delenv("BREATHVL_GRPC_PORT")
    g = GatewaySettings()
    assert (g.data_dir, g.job_ttl_s, g.job_timeout_s) == (Path("/srv/jobs"), 120, 3600)
    monkeypatch.setenv("BREATHVL_JOB_TTL_S", "10")
    with pytest.raises(ValidationError, match="job_ttl_s"):
        WorkerSettings()
