"""The visualisation module: sizes, colours and positions of what it draws, and videos."""

import imageio.v3 as iio
import numpy as np
import pytest

from ceril_jax import viz


def volume_with_events(height=6, width=8):
    """An event volume [H, W, 2] with one ON pixel, one OFF pixel and one tie."""
    counts = np.zeros((height, width, 2), np.int32)
    counts[2, 3, 0] = 1  # ON
    counts[4, 1, 1] = 3  # OFF
    counts[0, 7] = (2, 2)  # a tie: drawn as ON
    counts[5, 5] = (1, 2)  # OFF outnumbers ON
    return counts


def test_scale_reaches_the_short_side():
    assert viz.scale_for((40, 80)) == 8  # 40 * 8 = 320
    assert viz.scale_for((84, 84)) == 4  # 84 * 4 = 336 >= 320 > 84 * 3
    assert viz.scale_for((64, 64), short_side=160) == 3
    assert viz.scale_for((400, 500)) == 1


def test_events_in_polarity_colours_at_upscaled_positions():
    scale = 4
    image = viz.upscale(viz.events_rgb(volume_with_events()), scale)
    assert image.shape == (24, 32, 3) and image.dtype == np.uint8
    expected = np.empty((6, 8, 3), np.uint8)
    expected[:] = (16, 16, 22)  # dark background
    expected[2, 3] = expected[0, 7] = (60, 150, 255)  # ON blue
    expected[4, 1] = expected[5, 5] = (255, 60, 60)  # OFF red
    for y in range(24):
        for x in range(32):
            assert tuple(image[y, x]) == tuple(expected[y // scale, x // scale]), (y, x)


def test_event_panel_places_the_events_beside_the_frame():
    frame = np.zeros((6, 8))
    frame[1, 2] = 1.0  # one white pixel on black
    scale = 3
    panel = viz.event_panel(frame, volume_with_events(), scale)
    title = viz.titled(np.zeros((1, 1, 3), np.uint8), "x").shape[0] - 1  # the title strip's height
    width = 8 * scale
    # the frame, a gap, the events in a one-pixel border; the legend strip underneath
    assert panel.shape[1] == width + viz.GAP + width + 2
    assert panel.shape[0] > title + 6 * scale + 2
    y, x = title + 1 * scale, 2 * scale
    assert tuple(panel[y, x]) == (255, 255, 255) and tuple(panel[y, x - 1]) == (0, 0, 0)
    left = width + viz.GAP + 1  # inside the border
    y_on, x_on = title + 1 + 2 * scale, left + 3 * scale
    assert tuple(panel[y_on, x_on]) == (60, 150, 255)
    assert tuple(panel[y_on + scale - 1, x_on + scale - 1]) == (60, 150, 255)
    assert tuple(panel[y_on + scale, x_on]) == (16, 16, 22)
    y_off, x_off = title + 1 + 4 * scale, left + 1 * scale
    assert tuple(panel[y_off + 1, x_off + 1]) == (255, 60, 60)


def test_action_bar_marks_the_action_held():
    discrete = viz.action_bar(100, np.array(1), num_actions=2)
    assert tuple(discrete[9, 75]) == (235, 235, 235)  # action 1: the right cell is filled
    assert tuple(discrete[9, 25]) == (16, 16, 22)  # action 0's cell only outlined
    torque = viz.action_bar(100, np.array([1.0]), num_actions=0, limit=2.0)  # half the range to the right
    row = torque[9]
    filled = np.flatnonzero((row == (235, 235, 235)).all(axis=1))
    assert filled.min() == 50 and 70 <= filled.max() <= 76
    negative = viz.action_bar(100, np.array([-2.0]), num_actions=0, limit=2.0)[9]
    assert (negative[2:49] == (235, 235, 235)).all() and not (negative[52:] == (235, 235, 235)).all(axis=1).any()


def test_timeline_ticks_at_decision_times():
    strip = viz.timeline(101, ticks=[0.0, 0.25, 0.5], now=0.75, start=0.0, end=1.0)
    columns = np.flatnonzero((strip[3] == (235, 235, 235)).all(axis=1))
    assert columns.tolist() == [0, 25, 50]
    assert tuple(strip[0, 75]) == (60, 150, 255)  # the cursor


def test_spread_and_strips():
    assert viz.spread(10, 4) == [0, 3, 6, 9]
    assert viz.spread(2, 4) == [0, 1]
    a, b = np.zeros((4, 5, 3), np.uint8), np.zeros((7, 2, 3), np.uint8)
    assert viz.hstack([a, b]).shape == (7, 5 + viz.GAP + 2, 3)
    assert viz.vstack([a, b]).shape == (4 + viz.GAP + 7, 5, 3)


def test_write_video_gif_round_trip(tmp_path):
    frames = np.zeros((3, 16, 24, 3), np.uint8)
    frames[1, 4:8, 4:8] = (255, 60, 60)
    path = viz.write_video(tmp_path / "clip.gif", frames, fps=10)
    assert path == tmp_path / "clip.gif" and not list(tmp_path.glob("*.tmp"))
    back = iio.imread(path)
    assert back.shape[:3] == (3, 16, 24)
    assert np.abs(back[1, 5, 5, :3].astype(int) - (255, 60, 60)).max() <= 8  # GIF's palette
    auto = viz.write_video(tmp_path / "clip", frames)
    assert auto.suffix == (".mp4" if viz.has_ffmpeg() else ".gif") and auto.exists()
    with pytest.raises(ValueError, match="allowed video formats"):
        viz.write_video(tmp_path / "clip.avi", frames)


def test_write_video_mp4_pads_to_even_sizes(tmp_path):
    pytest.importorskip("imageio_ffmpeg")  # the `video` extra (in the test extra too)
    frames = np.zeros((4, 31, 47, 3), np.uint8)
    frames[:, 10:20, 10:20] = (60, 150, 255)
    path = viz.write_video(tmp_path / "clip.mp4", frames, fps=10)
    back = iio.imread(path)
    assert back.shape == (4, 32, 48, 3)  # padded with the background, not resized
    assert np.abs(back[2, 15, 15].astype(int) - (60, 150, 255)).max() <= 12  # H.264 is lossy
    assert np.abs(back[2, 31, 47].astype(int) - (16, 16, 22)).max() <= 12
    assert not list(tmp_path.glob("*.tmp*"))
