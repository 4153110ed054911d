"""The recording folder format (breathvl/io/recording.py) and the gateway's recording
writer and quota (services/gateway/recordings.py), without a network: frames.bin
round trip, a truncated last record ignored, a corrupt length an error naming the
file; the quota stopping a recording at the last complete frame; a full disk
stopping it the same way."""

from __future__ import annotations

import errno
import json
import time
from pathlib import Path

import numpy as np
import pytest

from breathvl.airway.map import AirwayMap
from breathvl.geometry import Intrinsics, Pose
from breathvl.io.case import read_camera, write_camera
from breathvl.io.recording import (
    FRAMES_BIN,
    RECORD_HEADER,
    InvalidRecording,
    RecordingInfo,
    frame_record,
    is_recording_id,
    iter_frame_records,
    read_recorded_poses,
    read_recording_info,
    write_recording_info,
    write_recording_video,
)
from breathvl.io.tum import TUM_HEADER
from breathvl.io.video import read_frames
from breathvl_wire.v1 import tracking_pb2
from services.common import wire
from services.gateway.recordings import Recording, RecordingQuota, effective_info, read_frames_bin

K = Intrinsics(fx=40.0, fy=40.0, cx=16.0, cy=12.0, width=32, height=24)


def frame(i: int, fmt: str = "png") -> tracking_pb2.Frame:
    rgb = np.full((24, 32, 3), 10 * i, dtype=np.uint8)
    rgb[:, : 2 + i] = 255
    return tracking_pb2.Frame(image=wire.encode_image(rgb, fmt), index=i, timestamp=i / 10)


def write_frames(path: Path, frames: list[tracking_pb2.Frame]) -> None:
    path.write_bytes(b"".join(frame_record(f.SerializeToString()) for f in frames))


def test_frames_bin_round_trip_keeps_the_bytes_as_sent(tmp_path: Path) -> None:
    sent = [frame(i, fmt) for i, fmt in enumerate(("png", "jpeg", "raw"))]
    write_frames(tmp_path / FRAMES_BIN, sent)
    got = list(read_frames_bin(tmp_path / FRAMES_BIN))
    assert [g.SerializeToString() for g in got] == [f.SerializeToString() for f in sent]
    assert [g.index for g in got] == [0, 1, 2] and got[2].timestamp == 0.2


@pytest.mark.parametrize("cut", [1, RECORD_HEADER.size - 1, RECORD_HEADER.size + 5])
def test_a_truncated_last_record_is_ignored(tmp_path: Path, cut: int) -> None:
    sent = [frame(i) for i in range(3)]
    write_frames(tmp_path / FRAMES_BIN, sent)
    last = len(frame_record(sent[2].SerializeToString()))
    data = (tmp_path / FRAMES_BIN).read_bytes()
    (tmp_path / FRAMES_BIN).write_bytes(data[: len(data) - last + cut])
    assert [f.index for f in read_frames_bin(tmp_path / FRAMES_BIN)] == [0, 1]


def test_a_corrupt_length_is_an_error_naming_the_file(tmp_path: Path) -> None:
    p = tmp_path / FRAMES_BIN
    write_frames(p, [frame(0)])
    good = p.read_bytes()
    p.write_bytes(good + RECORD_HEADER.pack(0xFFFFFFF0) + b"xx")
    with pytest.raises(InvalidRecording, match=rf"{p}: corrupt record length .* at byte {len(good)}"):
        list(iter_frame_records(p))


def test_recording_ids_never_name_a_path() -> None:
    assert is_recording_id("0123456789abcdef0123456789abcdef")
    for bad in ("..", "../etc", "0123456789ABCDEF0123456789ABCDEF", "a" * 31, "a" * 32 + "/x"):
        assert not is_recording_id(bad)


def info(rid: str = "ab" * 16) -> RecordingInfo:
    return RecordingInfo(recording_id=rid, session_id="cd" * 16, patient_id="P1",
                         map_version=2, method="navigator", schedule="replay", fps=10.0,
                         open={"patient_id": "P1", "fps": 10.0}, created=time.time())


def new_recording(folder: Path, quota: RecordingQuota) -> Recording:
    folder.mkdir(parents=True)
    write_camera(folder / "camera.json", K, 10.0)
    (folder / "poses.tum").write_text(TUM_HEADER + "\n")
    write_recording_info(folder, info(folder.name))
    return Recording(folder, info(folder.name), quota,
                     {"poses.tum": (folder / "poses.tum").stat().st_size})


def pose_update(i: int) -> tracking_pb2.PoseUpdate:
    pose = Pose.from_quaternion(np.array([1.0 + i, 2.0, 3.0]), np.array([1.0, 0.0, 0.0, 0.0]))
    return tracking_pb2.PoseUpdate(frame=i, timestamp=i / 10, pose=wire.pose_to_proto(pose),
                                   branch="Trachea", insertion_depth=0.1, status="ok",
                                   cost=float("nan"))


def test_a_recording_writes_what_the_reader_reads(tmp_path: Path) -> None:
    folder = tmp_path / ("ab" * 16)
    rec = new_recording(folder, RecordingQuota(tmp_path, 10**9))
    for i in range(3):
        assert rec.add(frame(i), pose_update(i), None) is None
    rec.close("complete", {"frames_tracked": 3})
    got = read_recording_info(folder)
    assert got.state == "complete" and got.frames == 3 and got.closed is not None
    poses = read_recorded_poses(folder)
    assert sorted(poses) == [0, 1, 2]
    assert np.allclose(poses[2][1].position, [3.0, 2.0, 3.0], atol=1e-9)
    # video.mp4 decodes to the frames (PNG: lossless in, mp4v out: close)
    frames = list(read_frames(folder / "video.mp4"))
    assert len(frames) == 3 and frames[0].shape == (24, 32, 3)
    assert json.loads((folder / "track.json").read_text())["frames_recorded"] == 3


def test_the_quota_stops_the_recording_at_the_last_complete_frame(tmp_path: Path) -> None:
    folder = tmp_path / ("ab" * 16)
    quota = RecordingQuota(tmp_path, 10**9)
    rec = new_recording(folder, quota)
    assert rec.add(frame(0), pose_update(0), None) is None
    one_frame = quota.used
    quota.limit_bytes = quota.used + one_frame + one_frame // 2  # room for one more frame
    assert rec.add(frame(1), pose_update(1), None) is None
    note = rec.add(frame(2), pose_update(2), None)
    assert note is not None and "quota" in note and "tracking goes on" in note
    assert rec.add(frame(3), pose_update(3), None) is None  # stopped: takes nothing more
    got = read_recording_info(folder)
    assert got.state == "stopped" and got.frames == 2 and "quota" in (got.stop_reason or "")
    assert [f.index for f in read_frames_bin(folder / FRAMES_BIN)] == [0, 1]
    assert sorted(read_recorded_poses(folder)) == [0, 1]


def test_the_quota_counts_every_recording_and_gives_room_back(tmp_path: Path) -> None:
    quota = RecordingQuota(tmp_path, 100)
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "f").write_bytes(b"x" * 60)
    assert quota.refresh() == 60
    assert quota.reserve(40) and not quota.reserve(1) and quota.full
    quota.release(40)
    (tmp_path / "a" / "f").unlink()  # a deleted recording
    assert quota.refresh() == 0 and quota.reserve(100)


def test_a_full_disk_stops_the_recording_and_cuts_the_partial_frame(tmp_path: Path) -> None:
    folder = tmp_path / ("ab" * 16)
    rec = new_recording(folder, RecordingQuota(tmp_path, 10**9))
    assert rec.add(frame(0), pose_update(0), None) is None
    real = rec._files["frames.jsonl"]

    class Full:
        def write(self, data: bytes) -> int:
            real.write(data[:5])  # a partial line, then ENOSPC
            raise OSError(errno.ENOSPC, "No space left on device")

        def __getattr__(self, name: str) -> object:
            return getattr(real, name)

    rec._files["frames.jsonl"] = Full()  # type: ignore[assignment]
    note = rec.add(frame(1), pose_update(1), None)
    rec._files["frames.jsonl"] = real
    assert note is not None and "the disk is full" in note
    assert read_recording_info(folder).state == "stopped"
    assert [f.index for f in read_frames_bin(folder / FRAMES_BIN)] == [0]
    assert sorted(read_recorded_poses(folder)) == [0]
    assert (folder / "frames.jsonl").read_text().count("\n") == 1


def test_a_recording_whose_gateway_died_reads_as_interrupted_and_gets_its_video(
        tmp_path: Path) -> None:
    folder = tmp_path / ("ab" * 16)
    rec = new_recording(folder, RecordingQuota(tmp_path, 10**9))
    for i in range(3):
        rec.add(frame(i), pose_update(i), None)
    # killed mid-frame: a partial record, recording.json still "recording"
    with (folder / FRAMES_BIN).open("ab") as f:
        f.write(frame_record(frame(3).SerializeToString())[:9])
    assert effective_info(folder, stale_after_s=3600).state == "recording"
    got = effective_info(folder, stale_after_s=-1)
    assert got.state == "interrupted" and got.frames == 3
    k, _ = read_camera(folder / "camera.json")
    n = write_recording_video(
        folder, lambda r, w, h: wire.decode_image(tracking_pb2.Frame.FromString(r).image, w, h))
    assert n == 3 and k.width == 32


def test_a_resumed_session_continues_its_recording_from_the_checkpoint(
        tmp_path: Path) -> None:
    folder = tmp_path / ("ab" * 16)
    quota = RecordingQuota(tmp_path, 10**9)
    rec = new_recording(folder, quota)
    for i in range(2):
        rec.add(frame(i), pose_update(i), None)
    checkpoint = json.loads(json.dumps(rec.position()))  # as the session checkpoint keeps it
    rec.add(frame(2), pose_update(2), None)  # recorded, then the gateway died
    rec.detach()
    again = Recording.resume(tmp_path, quota, checkpoint)
    assert again.id == rec.id and read_recording_info(folder).state == "recording"
    for i in (2, 3):  # the client sends the frames after the checkpoint again
        assert again.add(frame(i), pose_update(i), None) is None
    again.close("complete", {})
    assert [f.index for f in read_frames_bin(folder / FRAMES_BIN)] == [0, 1, 2, 3]
    assert sorted(read_recorded_poses(folder)) == [0, 1, 2, 3]
    assert read_recording_info(folder).frames == 4


def test_a_recorded_real_scope_is_a_case_of_its_cropped_frames(tmp_path: Path,
                                                               small_map: AirwayMap) -> None:
    """A session with optics: frames.bin keeps the frames as sent (the recording's
    size), recording.json the whole OpenSession (a replay sends the optics again);
    video.mp4 holds the cropped frames and camera.json the optics less the crop, the
    mask field of view beside it as fov.png: the folder is a case a QA job tracks as
    the session did."""
    from google.protobuf import json_format

    from breathvl.io.case import read_scope
    from breathvl.io.optics import ScopeOptics, Vignetting

    inside = np.zeros((24, 32), bool)
    inside[2:22, 3:29] = True
    vignetting = Vignetting(centre=(16.0, 12.0), radii=(0.0, 20.0), gain=(1.0, 0.6), frames=9)
    optics = ScopeOptics(crop=(6, 4, 32, 24), vignetting=vignetting,
                         fov=wire.InlineFovMask("mask", png=wire.mask_to_png(inside)))
    opened = tracking_pb2.OpenSession(patient_id="P1", camera=wire.intrinsics_to_proto(K),
                                      fps=10.0, optics=wire.optics_to_proto(optics, 32, 24))
    rec = Recording.start(tmp_path, RecordingQuota(tmp_path, 10**9), session_id="cd" * 16,
                          patient_id="P1", version=1, method="navigator", schedule="replay",
                          amap=small_map, open_msg=opened)
    sent = []
    for i in range(3):
        recorded = np.zeros((30, 44, 3), np.uint8)
        recorded[4:28, 6:38] = 40 * i + 60
        sent.append(tracking_pb2.Frame(image=wire.encode_image(recorded, "png"), index=i,
                                       timestamp=i / 10))
        assert rec.add(sent[-1], pose_update(i), None) is None
    rec.close("complete", {"frames_tracked": 3})
    folder = rec.folder
    assert [f.SerializeToString() for f in read_frames_bin(folder / FRAMES_BIN)] == \
        [f.SerializeToString() for f in sent]
    reopened = json_format.ParseDict(read_recording_info(folder).open, tracking_pb2.OpenSession())
    assert reopened.optics == opened.optics
    k, _, got = read_scope(folder / "camera.json")
    assert k == K and got is not None and got.crop is None and got.vignetting == vignetting
    assert got.fov is not None and got.fov.mask_file == folder / "fov.png"
    np.testing.assert_array_equal(got.fov_mask(32, 24), inside)
    frames = list(read_frames(folder / "video.mp4"))
    assert len(frames) == 3 and frames[0].shape == (24, 32, 3)
    assert abs(int(frames[2].mean()) - 140) <= 3  # the crop: no black border left
