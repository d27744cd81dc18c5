"""Pictures a person can read: frames and events upscaled, labelled, and written as video.

One module behind `evaluate` (episode videos), `events.show` (an event stream) and
`demo` (the paper's step figure). Frames are upscaled with nearest-neighbour so pixels
stay pixels (at least `SHORT_SIDE` pixels on the short side unless a `scale` is given);
events are drawn in saturated colours on a dark background (ON blue, OFF red, as in the
paper's figures), with a legend; text strips carry the simulated time, the action held,
the decision ticks and, for models with a projection head, its estimate of mu beside the
true mu. Videos are MP4 through imageio's ffmpeg plugin when `imageio-ffmpeg` is
installed (`pip install ceril_jax[video]`), GIF otherwise.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

ON = (60, 150, 255)  # brightness went up
OFF = (255, 60, 60)  # brightness went down
BACKGROUND = (16, 16, 22)
TEXT = (235, 235, 235)
MUTED = (120, 120, 130)
SHORT_SIDE = 320  # default size of a frame's short side, in pixels
GAP = 6


def scale_for(shape: Sequence[int], short_side: int = SHORT_SIDE) -> int:
    """The integer upscaling that brings the short side of an [H, W, ...] image to at
    least `short_side` pixels."""
    return max(1, math.ceil(short_side / min(shape[0], shape[1])))


def upscale(image: np.ndarray, scale: int) -> np.ndarray:
    """Nearest-neighbour upscaling of an [H, W, ...] image by an integer factor."""
    if scale < 1:
        raise ValueError(f"scale={scale!r} is invalid: allowed values are integers >= 1")
    return np.repeat(np.repeat(image, scale, axis=0), scale, axis=1)


def frame_rgb(frame) -> np.ndarray:
    """A grey [H, W] or RGB [H, W, 3] frame with values in [0, 1] -> [H, W, 3] uint8."""
    frame = np.clip(np.asarray(frame, np.float32), 0.0, 1.0)
    if frame.ndim == 2:
        frame = np.repeat(frame[..., None], 3, axis=-1)
    return np.round(frame * 255).astype(np.uint8)


def events_rgb(counts) -> np.ndarray:
    """ON/OFF event counts [H, W, 2] -> [H, W, 3] uint8: a pixel with any event is drawn
    in the colour of its majority polarity (ON on ties), every other pixel dark."""
    counts = np.asarray(counts)
    on, off = counts[..., 0], counts[..., 1]
    image = canvas(*counts.shape[:2])
    image[(on > 0) & (on >= off)] = ON
    image[(off > 0) & (off > on)] = OFF
    return image


def outlined(image: np.ndarray) -> np.ndarray:
    """`image` inside a one-pixel grey border (a dark event image's extent stays visible)."""
    out = np.pad(image, ((1, 1), (1, 1), (0, 0)))
    out[[0, -1], :] = MUTED
    out[:, [0, -1]] = MUTED
    return out


def _font(size: int):
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except (TypeError, OSError):  # Pillow without FreeType: the fixed bitmap font
        return ImageFont.load_default()


def text_strip(width: int, lines: Sequence[str | Sequence[tuple[str, tuple]]], size: int = 16) -> np.ndarray:
    """Lines of text on the dark background, `width` pixels wide. A line is a string, or
    a list of (text, colour) pieces drawn one after another; a piece whose text is
    `SWATCH` is a filled square of its colour."""
    from PIL import Image, ImageDraw

    font = _font(size)
    height = GAP + len(lines) * (size + 4)
    canvas = Image.new("RGB", (width, height), BACKGROUND)
    draw = ImageDraw.Draw(canvas)
    for i, line in enumerate(lines):
        x, y = GAP, GAP // 2 + i * (size + 4)
        for piece, colour in [(line, TEXT)] if isinstance(line, str) else line:
            if piece == SWATCH:
                draw.rectangle((x, y + 2, x + size - 2, y + size), fill=colour)
                x += size + 2
            else:
                draw.text((x, y), piece, fill=colour, font=font)
                x += int(draw.textlength(piece, font=font))
    return np.asarray(canvas)


SWATCH = "\0swatch"


def legend(width: int, size: int = 16) -> np.ndarray:
    """The polarity legend: a blue square 'ON: brighter', a red one 'OFF: darker'."""
    pieces = [(SWATCH, ON), (" ON: brighter     ", TEXT), (SWATCH, OFF), (" OFF: darker", TEXT)]
    return text_strip(width, [pieces], size)


def titled(image: np.ndarray, title: str, size: int = 16) -> np.ndarray:
    """`image` with a title strip above it."""
    return np.concatenate([text_strip(image.shape[1], [title], size), image], axis=0)


def canvas(height: int, width: int) -> np.ndarray:
    """An [height, width, 3] uint8 image of the background colour."""
    out = np.empty((height, width, 3), np.uint8)
    out[:] = BACKGROUND
    return out


def _stack(images: Sequence[np.ndarray], axis: int, gap: int) -> np.ndarray:
    """Images along `axis` (0: one above another, 1: side by side), `gap` pixels apart,
    aligned at the top left, on the background."""
    across = max(im.shape[1 - axis] for im in images)
    along = sum(im.shape[axis] for im in images) + gap * (len(images) - 1)
    out = canvas(*((along, across) if axis == 0 else (across, along)))
    start = 0
    for im in images:
        h, w = im.shape[:2]
        if axis == 0:
            out[start : start + h, :w] = im
        else:
            out[:h, start : start + w] = im
        start += im.shape[axis] + gap
    return out


def hstack(images: Sequence[np.ndarray], gap: int = GAP) -> np.ndarray:
    """Images side by side, top-aligned, on the background."""
    return _stack(images, 1, gap)


def vstack(images: Sequence[np.ndarray], gap: int = GAP) -> np.ndarray:
    """Images one above another, left-aligned, on the background."""
    return _stack(images, 0, gap)


def action_bar(width: int, action, num_actions: int = 0, limit: float = 1.0, height: int = 18) -> np.ndarray:
    """The action held. Discrete (`num_actions` > 0): one cell per action, the chosen one
    filled. Continuous: a bar from the centre to the action's value in [-limit, limit]."""
    bar = canvas(height, width)
    value = float(np.asarray(action).reshape(-1)[0])
    if num_actions > 0:
        edges = np.linspace(0, width, num_actions + 1).astype(int)
        for a in range(num_actions):
            left, right = edges[a] + 2, edges[a + 1] - 2
            bar[2:-2, left:right] = TEXT if a == int(value) else MUTED
            if a != int(value):
                bar[4:-4, left + 2 : right - 2] = BACKGROUND
    else:
        centre = width // 2
        end = centre + int(round(np.clip(value / limit, -1.0, 1.0) * (width // 2 - 2)))
        bar[:, centre - 1 : centre + 1] = MUTED
        left, right = sorted((centre, end))
        bar[3:-3, left : max(right, left + 1)] = TEXT
    return bar


def timeline(width: int, ticks: Sequence[float], now: float, start: float, end: float, height: int = 14) -> np.ndarray:
    """A time axis from `start` to `end`: a tick at every decision time in `ticks`, and a
    cursor at `now`."""
    strip = canvas(height, width)
    strip[height // 2, :] = MUTED
    span = max(end - start, 1e-9)

    def column(t):
        return int(np.clip((t - start) / span, 0.0, 1.0) * (width - 1))

    for t in ticks:
        if start <= t <= end:
            strip[2:-2, column(t)] = TEXT
    c = column(now)
    strip[:, max(c - 1, 0) : c + 2] = ON
    return strip


def number_line(name: str, values, colour=TEXT) -> list[tuple[str, tuple]]:
    """A labelled vector as one text line: 'name  +0.012  -0.300 ...'."""
    return [(f"{name:<9}", MUTED), ("  ".join(f"{v:+.3f}" for v in np.asarray(values).reshape(-1)), colour)]


def write_video(path: Path, frames, fps: float = 30.0) -> Path:
    """Write [T, H, W, 3] uint8 frames (an array or an iterable) as a video. `path`'s
    suffix picks the format; no suffix (or '.auto') picks MP4 when imageio-ffmpeg is
    installed and GIF otherwise. Returns the path written."""
    import imageio.v2 as imageio

    path = Path(path)
    if path.suffix in ("", ".auto"):
        path = path.with_suffix(".mp4" if has_ffmpeg() else ".gif")
    if path.suffix not in (".gif", ".mp4"):
        raise ValueError(f"{path}: allowed video formats are .gif and .mp4")
    if path.suffix == ".mp4" and not has_ffmpeg():
        raise ValueError(f"{path}: MP4 needs imageio's ffmpeg plugin (pip install imageio-ffmpeg), or write a .gif")
    path.parent.mkdir(parents=True, exist_ok=True)
    # Written to NAME.tmp.SUFFIX (ffmpeg picks its container by the suffix) and renamed
    # over `path` once complete, as atomic_write does.
    tmp = path.with_name(f"{path.stem}.tmp{path.suffix}")
    if path.suffix == ".gif":
        writer = imageio.get_writer(tmp, format="GIF", mode="I", duration=1000.0 / fps, loop=0)
    else:  # libx264's yuv420p wants even sizes: frames are padded to them (not resized)
        writer = imageio.get_writer(tmp, format="FFMPEG", fps=fps, macro_block_size=2, quality=8)
    try:
        with writer:
            for frame in frames:
                frame = np.asarray(frame)
                if path.suffix == ".mp4":
                    frame = _pad_even(frame)
                writer.append_data(frame)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    tmp.replace(path)
    return path


def _pad_even(frame: np.ndarray) -> np.ndarray:
    """`frame` padded at the bottom and right with the background to even sizes."""
    h, w = frame.shape[:2]
    if h % 2 == 0 and w % 2 == 0:
        return frame
    out = canvas(h + h % 2, w + w % 2)
    out[:h, :w] = frame
    return out


def has_ffmpeg() -> bool:
    try:
        import imageio_ffmpeg  # noqa: F401
    except ImportError:
        return False
    return True


def event_panel(frame, counts=None, scale: int | None = None, titles=("frame", "events")) -> np.ndarray:
    """A frame and (when given) its events side by side, upscaled to `scale` (default:
    `scale_for` the frame), titled, with the polarity legend under the events."""
    scale = scale or scale_for(np.shape(frame))
    parts = [titled(upscale(frame_rgb(frame), scale), titles[0])]
    if counts is not None:
        parts.append(titled(outlined(upscale(events_rgb(counts), scale)), titles[1]))
    image = hstack(parts)
    return vstack([image, legend(image.shape[1])]) if counts is not None else image


def film_length(film: dict) -> int:
    """The number of video frames (valid sub-steps up to the episode's end) in a film."""
    return int(np.asarray(film["valid"])[: _decisions(film)].sum())


def _decisions(film: dict) -> int:
    done = np.asarray(film["done"]) > 0
    return int(np.argmax(done)) + 1 if done.any() else len(done)


def spread(total: int, count: int) -> list[int]:
    """`count` indices evenly spaced over range(total), first and last included."""
    return sorted(set(np.linspace(0, max(total - 1, 0), min(count, total)).round().astype(int).tolist()))


def episode_frames(film: dict, *, scale: int | None = None, num_actions: int = 0, action_limit: float = 1.0, only=None):
    """The frames of an episode video, one per simulated sub-step (those numbered in
    `only`, when given): the frame, its events, the simulated time, the decision, the
    action held (bar), the decision ticks on a time axis, and mu beside the projection
    head's estimate of it when `film` has one.

    `film` (numpy, from `evaluate.film_episode`): `frames` [K, N, H, W(, 3)], `valid`
    [K, N], `frame_time` [K, N], `action` [K, ...], `done` [K]; optional `events`
    [K, N, H, W, 2], `physics` and `estimate` [K, S] (mu when decision k was taken)."""
    decisions = _decisions(film)
    valid, times = np.asarray(film["valid"]), np.asarray(film["frame_time"])
    # Decision k is taken when decision k - 1's last frame was integrated (at 0 first).
    starts = np.concatenate([[0.0], [times[k][valid[k]].max() for k in range(decisions - 1)]])
    window = 25 * (float(np.median(np.diff(starts))) if decisions > 1 else 1.0)
    events = film.get("events")
    index = -1
    for k in range(decisions):
        for j in np.flatnonzero(valid[k]):
            index += 1
            if only is not None and index not in only:
                continue
            panel = event_panel(film["frames"][k, j], None if events is None else events[k, j], scale)
            width = panel.shape[1]
            t = float(times[k, j])
            lines = [f"t = {t:6.3f} s    decision {k + 1}    action {_action_text(film['action'][k], num_actions)}"]
            parts = [panel, text_strip(width, lines), action_bar(width, film["action"][k], num_actions, action_limit)]
            parts.append(timeline(width, starts, t, t - window, t + window / 4))
            if film.get("estimate") is not None:
                mu = [number_line("mu", film["physics"][k]), number_line("estimate", film["estimate"][k], ON)]
                parts.append(text_strip(width, mu))
            yield vstack(parts)


def _action_text(action, num_actions: int) -> str:
    value = np.asarray(action).reshape(-1)
    return f"{int(value[0])} (of 0..{num_actions - 1})" if num_actions else " ".join(f"{v:+.2f}" for v in value)


def png_bytes(image: np.ndarray) -> bytes:
    """An [H, W, 3] uint8 image as PNG file contents (for `run_folder.atomic_write`)."""
    import io

    import imageio.v3 as iio

    buf = io.BytesIO()
    iio.imwrite(buf, image, extension=".png")
    return buf.getvalue()
