"""``/v1/recordings``: the recorded ``Track`` sessions (``OpenSession.options.record``)
under ``data_dir/recordings/<recording_id>/`` (:mod:`breathvl.io.recording`): list,
describe, download as a ``tar.gz`` (streamed) and delete. Logs name recordings by
id and patients by their tag, never by id."""

from __future__ import annotations

import logging
import queue
import shutil
import tarfile
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from fastapi import APIRouter, Depends, HTTPException
from fastapi.responses import StreamingResponse
from pydantic import BaseModel, Field

from breathvl.io.recording import VIDEO_MP4, InvalidRecording, RecordingInfo, is_recording_id
from services.common.metrics import ERRORS
from services.common.patients import patient_tag
from services.gateway.recordings import (
    build_video,
    effective_info,
    recording_folder,
    recordings_root,
)
from services.gateway.rest.deps import AUTH_DETAIL, SERVICE, State, require_token
from services.gateway.rest.errors import problem

log = logging.getLogger("breathvl.gateway.rest")

router = APIRouter(prefix="/v1/recordings", tags=["recordings"],
                   responses={401: problem(AUTH_DETAIL)},
                   dependencies=[Depends(require_token)])

CHUNK = 1 << 16
BAD_ID = "invalid recording id: it must be 32 lowercase hex digits (as SessionStatus.recording_id gives it)"


class RecordingSummary(BaseModel):
    recording_id: str
    created: float = Field(description="Unix time, s")
    closed: float | None = Field(description="Unix time, s; null while recording")
    state: str = Field(description="recording, complete, stopped or interrupted")
    stop_reason: str | None
    frames: int
    bytes: int
    method: str
    schedule: str
    map_version: int
    patient_id: str
    session_id: str


class RecordingList(BaseModel):
    recordings: list[RecordingSummary]


class RecordingDetail(RecordingSummary):
    fps: float
    open: dict[str, Any] = Field(description="the session's OpenSession (protobuf JSON)")
    files: dict[str, int] = Field(description="file name -> bytes")


def _summary(info: RecordingInfo) -> dict[str, Any]:
    return {k: getattr(info, k) for k in RecordingSummary.model_fields}


def _stale_after(state: State) -> float:
    return float(state.settings.checkpoint_ttl_s)


def _folder(state: State, recording_id: str) -> Path:
    """The recording's folder: 422 for an id that is no recording id (never a
    path), 404 naming an unknown one."""
    if not is_recording_id(recording_id):
        ERRORS.labels(service=SERVICE, kind="invalid_recording_id").inc()
        raise HTTPException(status_code=422, detail=BAD_ID)
    folder = recording_folder(recordings_root(state.settings.data_dir), recording_id)
    if folder is None:
        ERRORS.labels(service=SERVICE, kind="unknown_recording").inc()
        raise HTTPException(status_code=404, detail=f"unknown recording {recording_id}: "
                            "never recorded here, or deleted")
    return folder


def _info(state: State, folder: Path) -> RecordingInfo:
    try:
        return effective_info(folder, _stale_after(state))
    except InvalidRecording as e:
        raise HTTPException(status_code=500, detail=f"recording {folder.name} is unreadable: "
                            f"{str(e).replace(str(folder.parent), '.')}") from None


@router.get("", response_model=RecordingList, summary="List the recorded sessions")
def list_recordings(state: State) -> RecordingList:
    root = recordings_root(state.settings.data_dir)
    out = []
    for folder in sorted(root.iterdir()) if root.is_dir() else []:
        if recording_folder(root, folder.name) is None:
            continue
        try:
            info = effective_info(folder, _stale_after(state))
        except InvalidRecording:
            continue
        out.append(RecordingSummary(**_summary(info)))
    out.sort(key=lambda r: r.created)
    return RecordingList(recordings=out)


@router.get("/{recording_id}", response_model=RecordingDetail,
            summary="A recording's settings, state and files",
            responses={404: problem("unknown recording"), 422: problem(BAD_ID)})
def get_recording(state: State, recording_id: str) -> RecordingDetail:
    folder = _folder(state, recording_id)
    info = _info(state, folder)
    files = {p.name: p.stat().st_size for p in sorted(folder.iterdir()) if p.is_file()}
    return RecordingDetail(**_summary(info), fps=info.fps, open=info.open, files=files)


class _Pipe:
    """A file-like sink for ``tarfile`` whose writes become the chunks of a response
    (a bounded queue: the archive is built as fast as the client reads it)."""

    def __init__(self) -> None:
        self.chunks: queue.Queue[bytes | None] = queue.Queue(maxsize=16)
        self.cancelled = threading.Event()

    def write(self, data: bytes) -> int:
        while True:
            if self.cancelled.is_set():
                raise BrokenPipeError("the download was cancelled")
            try:
                self.chunks.put(bytes(data), timeout=0.5)
                return len(data)
            except queue.Full:
                continue

    def close(self) -> None:
        pass


def _archive(folder: Path) -> Iterator[bytes]:
    pipe = _Pipe()

    def produce() -> None:
        try:
            with tarfile.open(fileobj=pipe, mode="w|gz", bufsize=CHUNK) as tar:  # type: ignore[call-overload]
                for p in sorted(folder.iterdir()):
                    if p.is_file() and not p.is_symlink() and not p.name.endswith(".tmp"):
                        tar.add(str(p), arcname=f"{folder.name}/{p.name}", recursive=False)
        except (OSError, tarfile.TarError) as e:
            if not pipe.cancelled.is_set():
                log.warning("recording archive failed", extra={"recording": folder.name,
                                                               "reason": str(e)})
        finally:
            while True:
                try:
                    pipe.chunks.put(None, timeout=0.5)
                    break
                except queue.Full:
                    if pipe.cancelled.is_set():
                        break

    threading.Thread(target=produce, name=f"archive-{folder.name[:8]}", daemon=True).start()
    try:
        while (chunk := pipe.chunks.get()) is not None:
            yield chunk
    finally:
        pipe.cancelled.set()


@router.get("/{recording_id}/archive", summary="Download a recording as a tar.gz",
            response_class=StreamingResponse,
            responses={200: {"content": {"application/gzip": {}},
                             "description": "the folder <recording_id>/ as a gzipped tar"},
                       404: problem("unknown recording"), 422: problem(BAD_ID)})
def archive_recording(state: State, recording_id: str) -> StreamingResponse:
    folder = _folder(state, recording_id)
    info = _info(state, folder)
    if info.state != "recording" and not (folder / VIDEO_MP4).is_file():
        try:  # a recording whose gateway died before building it
            build_video(folder)
        except (OSError, InvalidRecording) as e:
            log.warning("video.mp4 not rebuilt", extra={"recording": folder.name,
                                                       "reason": str(e)})
    log.info("recording downloaded", extra={"recording": folder.name,
                                            "patient": patient_tag(info.patient_id)})
    return StreamingResponse(
        _archive(folder), media_type="application/gzip",
        headers={"Content-Disposition": f'attachment; filename="{folder.name}.tar.gz"'})


@router.delete("/{recording_id}", summary="Delete a recording",
               responses={404: problem("unknown recording"), 422: problem(BAD_ID),
                          409: problem("the recording is still being written")})
def delete_recording(state: State, recording_id: str) -> dict[str, Any]:
    folder = _folder(state, recording_id)
    info = _info(state, folder)
    if info.state == "recording":
        raise HTTPException(status_code=409, detail=f"recording {recording_id} is still being "
                            "written: close its session first")
    shutil.rmtree(folder)
    log.info("recording deleted", extra={"recording": recording_id,
                                         "patient": patient_tag(info.patient_id)})
    return {"recording_id": recording_id, "deleted": True}
