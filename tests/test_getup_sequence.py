"""tools/getup_sequence.py without a browser: the picture helpers, that a seeded start pose replays one trial
exactly, and that the pre-check (the shared trial loop) reproduces the viewer's own stepping, which is what
lets it stand in for the viewer run (the browser side is in tests/test_viewer_browser.py)."""

from __future__ import annotations

import argparse

import numpy as np
import pytest

from tools import getup_sequence as gs


def test_stitch_puts_frames_side_by_side_with_gaps():
    frames = [np.full((5, w, 3), k, dtype=np.uint8) for k, w in enumerate((4, 3, 2))]
    row = gs.stitch(frames, gap=2, background=255)
    assert row.shape == (5, 4 + 2 + 3 + 2 + 2, 3)
    assert (row[:, :4] == 0).all() and (row[:, 4:6] == 255).all() and (row[:, 6:9] == 1).all()
    assert (row[:, -2:] == 2).all()
    with pytest.raises(ValueError):
        gs.stitch([np.zeros((5, 2, 3), np.uint8), np.zeros((6, 2, 3), np.uint8)])


def test_captioned_row_has_the_expected_size():
    frame = np.zeros((gs.FRAME_PX, gs.FRAME_PX, 3), dtype=np.uint8)
    row = gs.stitch([gs.with_caption(frame, "t = 0 s", False), gs.with_caption(frame, "t = 1 s  standing", True)])
    assert (row.shape[1], row.shape[0]) == gs.expected_size(2)


def test_times_steps_and_crop():
    assert gs.parse_times("0, 1,2.5") == [0.0, 1.0, 2.5]
    for bad in ("", "1,1", "2,1", "-1,2"):
        with pytest.raises(argparse.ArgumentTypeError):
            gs.parse_times(bad)
    assert gs.step_counts([0.0, 1.0, 2.5], 0.02) == [0, 50, 75]
    canvas = {"x": 10.0, "y": 0.0, "width": 800.0, "height": 600.0}
    box = gs.crop_box(canvas, fraction=0.5, centre_y=0.9)  # pushed back inside the canvas
    assert box["width"] == box["height"] == 300.0 and box["x"] == 10.0 + 250.0 and box["y"] == 300.0


@pytest.fixture(scope="module")
def core():
    from fallrec.app.sim_core import SimCore

    c = SimCore()  # an untrained "MoE policy": its trials are as deterministic as a trained one's
    yield c
    c.close()


def test_seeded_start_pose_replays_the_trial_exactly(core):
    steps = [0, 10, 10]
    first, rec = gs.run_trial(core, "prone", 3, steps)
    gs.run_trial(core, "supine", 0, steps)  # whatever ran in between (the viewer's env has a past)
    again, _ = gs.run_trial(core, "prone", 3, steps)
    for a, b in zip(first, again, strict=True):
        np.testing.assert_array_equal(a["qpos"], b["qpos"])
    assert np.abs(first[-1]["qpos"] - first[0]["qpos"]).max() > 1e-3  # it did move
    assert rec.valid.shape == (1, 20) and [st["t"] for st in first] == [0.0, 0.2, 0.4]
    starts = [gs.run_trial(core, "prone", s, [0, 1])[0][0]["qpos"] for s in range(4)]
    assert any(np.abs(s - starts[0]).max() > 1e-6 for s in starts[1:]), "the seed does not choose the pose"


def test_precheck_reproduces_the_viewer_stepping(core):
    """The pre-check's trial loop and SimCore.step (what the Step button runs) give the same trial, bit for bit,
    and the per-step states the viewer run records make the same record for the success rule."""
    precheck, rec = gs.run_trial(core, "left", 1, [0, 5, 5])
    start, t0 = gs.start_trial(core, "left", 1), core.t
    per_step = []
    for _ in range(10):
        core.step()
        per_step.append(gs.sample(core.env, core.t - t0))
    viewer = gs.mark_unstable([start, per_step[4], per_step[9]], start)
    assert gs.compare(viewer, precheck) == {"max_abs_qpos_diff": 0.0, "identical": True, "same_standing_flags": True}
    again = gs.record_of(per_step, start, core.env.step_dt)
    for name in ("base_height", "uprightness", "valid"):
        np.testing.assert_array_equal(getattr(again, name), getattr(rec, name))
    assert gs.succeeded(again, core.env.criteria) == gs.succeeded(rec, core.env.criteria)


def test_slope_names_and_range():
    assert gs.stem("left") == "getup_left" and gs.stem("left", 15.0) == "getup_left_slope15"
    assert gs.stem("prone", 7.5) == "getup_prone_slope7.5"
    args = gs.build_parser().parse_args(["--slope-deg", "15"])
    assert (args.slope_deg, args.slope_heading) == (15.0, 90.0)
    for bad in ("-1", "25"):
        with pytest.raises(SystemExit):
            gs.build_parser().parse_args(["--slope-deg", bad])


def test_slope_trial_starts_on_the_tilted_ground(core):
    """--slope-deg tilts the viewer's ground before the start pose, which is placed on it: the same pose as on
    flat ground, rotated with the ground, at the same height above it; and the next flat trial is flat again."""
    flat, _ = gs.run_trial(core, "supine", 2, [0, 1])
    tilted, _ = gs.run_trial(core, "supine", 2, [0, 1], terrain=(15.0, 90.0))
    assert core.terrain == (15.0, 90.0) and core.env.params.slope[0] == pytest.approx(np.deg2rad(15.0))
    assert tilted[0]["base_height"] == pytest.approx(flat[0]["base_height"], abs=1e-6)
    assert np.abs(tilted[0]["qpos"][3:7] - flat[0]["qpos"][3:7]).max() > 0.05  # the base orientation turned
    again, _ = gs.run_trial(core, "supine", 2, [0, 1])
    assert core.terrain == (0.0, 0.0)
    np.testing.assert_array_equal(again[0]["qpos"], flat[0]["qpos"])
