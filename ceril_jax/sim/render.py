"""A small differentiable rasteriser: signed-distance shapes with soft edges.

Every shape is a signed distance field (SDF) evaluated at the output pixel centres, in
gymnasium's own screen coordinates (pixels of its pygame surface, y pointing up as before
gymnasium's final vertical flip). A shape's coverage of a pixel is a linear ramp of its
SDF one output pixel wide, so edges are anti-aliased and the image is differentiable in
the shape parameters (the gradient lives on the edges). Layers are composited with the
"over" operator, in grey scale (luma of gymnasium's RGB colours) or in RGB.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np

# ITU-R BT.601 luma, the weights of `cv2.cvtColor(..., COLOR_RGB2GRAY)` and PIL's "L".
LUMA = np.array([0.299, 0.587, 0.114], dtype=np.float32)
WHITE = (255, 255, 255)


@dataclass(frozen=True)
class Viewport:
    """Maps an output image of `height` x `width` pixels onto a rectangle of the screen.

    `screen` is gymnasium's surface size (width, height); `crop` selects the part of it
    that is drawn, as (left, right, bottom, top) fractions of the screen with y up, so
    (0, 1, 0.4, 0.8) keeps the band between 40% and 80% of the height.
    """

    height: int
    width: int
    screen: tuple[float, float]
    crop: tuple[float, float, float, float] = (0.0, 1.0, 0.0, 1.0)
    rgb: bool = False

    @property
    def channels(self) -> int:
        return 3 if self.rgb else 1

    def screen_slices(self) -> tuple[slice, slice]:
        """The crop as row and column slices of the screen's image (row 0 on top)."""
        sw, sh = self.screen
        left, right, bottom, top = self.crop
        rows = slice(int(round((1 - top) * sh)), int(round((1 - bottom) * sh)))
        return rows, slice(int(round(left * sw)), int(round(right * sw)))

    def grid(self) -> tuple[np.ndarray, np.ndarray, float]:
        """Pixel-centre coordinates sx [1, W], sy [H, 1] (screen units) and pixel size."""
        sw, sh = self.screen
        left, right, bottom, top = self.crop
        x0, x1 = left * sw, right * sw
        y0, y1 = bottom * sh, top * sh
        px_w = (x1 - x0) / self.width
        px_h = (y1 - y0) / self.height
        sx = x0 + (np.arange(self.width, dtype=np.float32) + 0.5) * px_w
        sy = y1 - (np.arange(self.height, dtype=np.float32) + 0.5) * px_h  # row 0 on top
        return sx[None, :], sy[:, None], float(np.sqrt(px_w * px_h))


def colour(rgb: Sequence[float], viewport: Viewport) -> np.ndarray:
    """A gymnasium 0-255 RGB colour as this viewport's channels in [0, 1]."""
    c = np.asarray(rgb, dtype=np.float32) / 255.0
    return c if viewport.rgb else np.array([c @ LUMA], dtype=np.float32)


def _safe_norm(x, y):
    # sqrt has an infinite derivative at 0; the floor keeps gradients finite.
    return jnp.sqrt(jnp.maximum(x * x + y * y, 1e-12))


def sdf_circle(sx, sy, cx, cy, radius):
    return _safe_norm(sx - cx, sy - cy) - radius


def sdf_box(sx, sy, cx, cy, half_w, half_h, angle=0.0):
    """Rectangle centred at (cx, cy), rotated counter-clockwise by `angle` (y up)."""
    c, s = jnp.cos(angle), jnp.sin(angle)
    dx, dy = sx - cx, sy - cy
    lx = jnp.abs(c * dx + s * dy) - half_w
    ly = jnp.abs(-s * dx + c * dy) - half_h
    outside = _safe_norm(jnp.maximum(lx, 0.0), jnp.maximum(ly, 0.0))
    inside = jnp.minimum(jnp.maximum(lx, ly), 0.0)
    return jnp.where((lx > 0) | (ly > 0), outside, inside)


def sdf_segment(sx, sy, ax, ay, bx, by, half_width):
    """A line from a to b, `half_width` thick on each side, with round caps."""
    px, py = sx - ax, sy - ay
    ux, uy = bx - ax, by - ay
    h = jnp.clip((px * ux + py * uy) / jnp.maximum(ux * ux + uy * uy, 1e-12), 0.0, 1.0)
    return _safe_norm(px - h * ux, py - h * uy) - half_width


def sdf_polyline(sx, sy, points: np.ndarray, half_width):
    """Distance to an open polyline (static geometry: evaluated once, eagerly)."""
    d = jnp.full(jnp.broadcast_shapes(sx.shape, sy.shape), jnp.inf)
    for (ax, ay), (bx, by) in zip(points[:-1], points[1:]):
        d = jnp.minimum(d, sdf_segment(sx, sy, ax, ay, bx, by, half_width))
    return d


def sdf_convex_polygon(sx, sy, points: np.ndarray):
    """Max of the edges' half-plane distances: exact inside, a bound outside."""
    pts = np.asarray(points, dtype=np.float64)
    if _signed_area(pts) < 0:  # make the vertices counter-clockwise
        pts = pts[::-1]
    d = -jnp.inf
    for (ax, ay), (bx, by) in zip(pts, np.roll(pts, -1, axis=0)):
        nx, ny = by - ay, -(bx - ax)  # outward normal of a counter-clockwise edge
        norm = np.hypot(nx, ny)
        d = jnp.maximum(d, ((sx - ax) * nx + (sy - ay) * ny) / norm)
    return d


def _signed_area(pts: np.ndarray) -> float:
    x, y = pts[:, 0], pts[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def coverage(sdf, pixel_size: float):
    """Fraction of a pixel covered by the shape: a one-pixel-wide ramp across the edge."""
    return jnp.clip(0.5 - sdf / pixel_size, 0.0, 1.0)


def over(image, alpha, rgb: np.ndarray):
    """Paint a layer of coverage `alpha` [H, W] and colour `rgb` [C] onto image [H, W, C]."""
    a = alpha[..., None]
    return image * (1.0 - a) + a * rgb


@dataclass(frozen=True)
class Overlay:
    """Static layers collapsed into one premultiplied layer: out = img * (1 - a) + p.

    Compositing with "over" is associative, so any stack of static shapes is one
    (alpha, premultiplied colour) pair, computed once at construction.
    """

    alpha: np.ndarray  # [H, W, 1]
    premultiplied: np.ndarray  # [H, W, C]

    @staticmethod
    def build(viewport: Viewport, layers) -> Overlay:
        c = viewport.channels
        alpha = jnp.zeros((viewport.height, viewport.width, 1), jnp.float32)
        pre = jnp.zeros((viewport.height, viewport.width, c), jnp.float32)
        for a, rgb in layers:
            a = jnp.broadcast_to(a, (viewport.height, viewport.width))[..., None]
            pre = pre * (1.0 - a) + a * rgb
            alpha = alpha * (1.0 - a) + a
        return Overlay(np.asarray(alpha), np.asarray(pre))

    def apply(self, image):
        return image * (1.0 - self.alpha) + self.premultiplied


def finish(image, viewport: Viewport):
    """[H, W, C] -> [H, W] grey or [H, W, 3] RGB, float32 in [0, 1]."""
    image = jnp.clip(image, 0.0, 1.0)
    return image if viewport.rgb else image[..., 0]
