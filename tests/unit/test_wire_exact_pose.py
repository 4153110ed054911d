"""A pose crosses the wire bit for bit (``Pose.rotation``), so the stack's poses
equal the library's."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from breathvl.geometry import Pose
from breathvl_wire.v1 import common_pb2
from services.common import wire


def test_the_rotation_matrix_round_trips_bit_for_bit() -> None:
    rng = np.random.default_rng(5)
    for rot in Rotation.random(50, random_state=7).as_matrix():
        pose = Pose(rot, rng.normal(size=3) * 30.0)
        back = wire.pose_from_proto(common_pb2.Pose.FromString(
            wire.pose_to_proto(pose).SerializeToString()))
        assert back.rotation.tobytes() == pose.rotation.tobytes()
        assert back.position.tobytes() == pose.position.tobytes()


def test_a_pose_without_the_matrix_is_read_from_its_quaternion() -> None:
    rot = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    msg = wire.pose_to_proto(Pose(rot, np.zeros(3)))
    del msg.rotation[:]
    np.testing.assert_allclose(wire.pose_from_proto(msg).rotation, rot, atol=1e-12)


@pytest.mark.parametrize("values", [[1.0] * 9, [1.0, 0, 0, 0, 1, 0, 0, 0, -1.0], [0.0] * 8,
                                    [float("nan")] + [0.0] * 8])
def test_a_rotation_that_is_not_one_is_refused(values: list[float]) -> None:
    msg = common_pb2.Pose(orientation=common_pb2.Quaternion(w=1.0), rotation=values)
    with pytest.raises(ValueError, match="rotation"):
        wire.pose_from_proto(msg)


def test_poses_go_as_one_by_one() -> None:
    rots = Rotation.random(20, random_state=3).as_matrix()
    poses = [Pose(r, np.full(3, float(i))) for i, r in enumerate(rots)]
    batch = wire.poses_to_proto(poses)
    assert [m.SerializeToString() for m in batch] == \
        [wire.pose_to_proto(p).SerializeToString() for p in poses]
    assert wire.poses_to_proto([]) == []


def test_poses_are_read_as_one_by_one() -> None:
    rots = Rotation.random(20, random_state=4).as_matrix()
    msgs = wire.poses_to_proto([Pose(r, np.full(3, float(i))) for i, r in enumerate(rots)])
    batch = wire.poses_from_proto(msgs)
    single = [wire.pose_from_proto(m) for m in msgs]
    assert [p.matrix.tobytes() for p in batch] == [p.matrix.tobytes() for p in single]
    del msgs[3].rotation[:]   # one without the matrix: each read on its own
    assert wire.poses_from_proto(msgs)[3].matrix.tobytes() == \
        wire.pose_from_proto(msgs[3]).matrix.tobytes()
    msgs[5].rotation[:] = [1.0] * 9
    with pytest.raises(ValueError, match="rotation"):
        wire.poses_from_proto(msgs)
