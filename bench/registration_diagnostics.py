"""Diagnostics of the FAM cost on a tracked case: is the cost lowest at the truth?

For every registered frame of a ``breath-vl`` (or other) run, compares the cost at
the ground-truth pose with the cost where the optimizer ended, and the position
error before and after registration, separately for frames that started from a
semantic pose and frames warm-started from the previous one. For the
``navigator`` the end point is its reported pose (after the hypotheses and the
refinement), its start the previous frame's pose, and the cost its own (the
navigator's weights and depth grid). A measurement, not a test.

    .venv/bin/python bench/registration_diagnostics.py --case out/bench/cases/seed-101 \
        --method breath-vl --frames 450
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np

from breathvl.geometry import rotation_angle
from breathvl.io.case import read_case
from breathvl.io.video import read_frames
from breathvl.perception.stage import LocalPerception
from breathvl.registration.stage import LocalRegistrar
from breathvl.thread_pools import limit_thread_pools
from breathvl.tracking.run import TrackOptions, build_tracker


def main() -> None:
    limit_thread_pools()  # one BLAS and one OpenCV thread, as the breathvl command
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", type=Path, required=True)
    ap.add_argument("--method", default="breath-vl")
    ap.add_argument("--frames", type=int, default=450)
    args = ap.parse_args()
    case = read_case(args.case)
    tracker, fps = build_tracker(args.case, TrackOptions(method=args.method))
    registrar = tracker.registrar
    assert isinstance(registrar, LocalRegistrar), "the method must register (in process)"
    perception = tracker.perception
    assert isinstance(perception, LocalPerception)
    calls: list[tuple[Any, Any]] = []
    optimize = registrar.optimizer.optimize

    def recording(cost: Any, obs: Any, init: Any) -> Any:
        result = optimize(cost, obs, init)
        calls.append((init, result))
        return result

    registrar.optimizer.optimize = recording  # type: ignore[method-assign, assignment]
    depths: list[Any] = []
    hypotheses = registrar.register_hypotheses

    def recording_hypotheses(depth: Any, *rest: Any, **kw: Any) -> Any:
        depths.append(depth)  # the navigator: its reported pose is the tracker's answer
        return hypotheses(depth, *rest, **kw)

    registrar.register_hypotheses = recording_hypotheses  # type: ignore[method-assign]
    rows = []
    for i, frame in enumerate(read_frames(args.case / "video.mp4")):
        if i >= args.frames:
            break
        n, nd = len(calls), len(depths)
        previous = tracker.state.pose
        update = tracker.process(frame, i, i / fps)
        if not case.labels[i].has_gt:
            continue
        gt = case.poses_gt[i]
        cost = registrar.cost(perception.response)
        if len(depths) > nd and update.cost is not None:  # the navigator
            obs = cost.observe(depths[-1], ())
            end = update.pose
            end_cost, init = float(update.cost), previous
        elif len(calls) > n:
            init_pose, res = calls[-1]
            obs = cost.observe(perception.depth_estimator.estimate(frame), update.landmarks)
            end, end_cost, init = res.pose, float(res.cost), init_pose
        else:
            continue
        at_gt = float(cost.evaluate(gt.rotation[None], gt.position[None], obs).total[0])
        rows.append((update.semantic_valid, np.linalg.norm(init.position - gt.position),
                     np.linalg.norm(end.position - gt.position),
                     np.degrees(rotation_angle(end.rotation, gt.rotation)),
                     end_cost, at_gt))
    a = np.array(rows, dtype=float)
    print(f"{args.case.name} {args.method}: {len(a)} registered frames with ground truth")
    for name, m in (("semantic start", a[:, 0] == 1), ("warm start", a[:, 0] == 0)):
        if not m.any():
            continue
        print(f"  {name:15s} {int(m.sum()):4d} frames: position error median "
              f"{np.median(a[m, 1]):.1f} -> {np.median(a[m, 2]):.1f} mm, rotation error "
              f"median {np.median(a[m, 3]):.0f} deg; cost median at end {np.median(a[m, 4]):.3f}, "
              f"at truth {np.median(a[m, 5]):.3f}; truth cheaper than end on "
              f"{100 * np.mean(a[m, 5] < a[m, 4]):.0f} %")


if __name__ == "__main__":
    main()
