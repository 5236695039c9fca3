"""Procedural textures for the synthetic scenes (:mod:`fsi2p.data.synth`).

Three families, because the benchmark must be hard in the ways FS-I2P cares about:

- *distinctive*: fractal value noise, coloured blobs, posters of random shapes — each location looks different;
- *repetitive*: checkerboards, tiles, stripes, grids, bricks, dots — one period repeated, and the scene uses the same
  pattern at two or three physical scales so it appears at several image scales (the paper's scale ambiguity);
- *nearly textureless*: a flat colour with a barely visible noise.

A texture is a mip pyramid of float32 RGB albedo in [0, 1]; sampling is bilinear at a per-pixel level chosen from the
pixel footprint, so distant fine patterns average out instead of aliasing. Everything is drawn from a numpy
``Generator``, so the same seed gives the same texels.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

DISTINCTIVE_KINDS = ("noise", "wood", "blobs", "poster")
REPETITIVE_KINDS = ("checker", "tiles", "stripes", "grid", "bricks", "dots")
PLAIN_KINDS = ("plain",)


@dataclass
class Texture:
    """A mip-mapped albedo texture.

    ``levels[0]`` is (h, w, 3) float32 in [0, 1]; ``levels[k]`` halves both sides (area average). ``wrap`` tiles the
    texture (repetitive patterns, seamless noise); otherwise coordinates are clamped (posters).
    """

    kind: str
    levels: list[np.ndarray]
    wrap: bool = True
    family: str = "distinctive"  # "distinctive" | "repetitive" | "plain"

    @property
    def shape(self) -> tuple[int, int]:
        return self.levels[0].shape[0], self.levels[0].shape[1]


def build_pyramid(image: np.ndarray, min_size: int = 1) -> list[np.ndarray]:
    """(h, w, 3) float32 -> list of levels, each half the previous by 2x2 area averaging (exact for wrap)."""
    levels = [np.ascontiguousarray(image, dtype=np.float32)]
    while min(levels[-1].shape[:2]) >= 2 * min_size and min(levels[-1].shape[:2]) > 1:
        img = levels[-1]
        h2, w2 = img.shape[0] // 2, img.shape[1] // 2
        img = img[: 2 * h2, : 2 * w2]
        levels.append(0.25 * (img[0::2, 0::2] + img[1::2, 0::2] + img[0::2, 1::2] + img[1::2, 1::2]))
    return levels


def make_texture(kind: str, image: np.ndarray, wrap: bool = True) -> Texture:
    family = "repetitive" if kind in REPETITIVE_KINDS else "plain" if kind in PLAIN_KINDS else "distinctive"
    return Texture(kind=kind, levels=build_pyramid(np.clip(image, 0.0, 1.0)), wrap=wrap, family=family)


# ----------------------------------------------------------------------------------------------------------------
# colours


def random_color(rng: np.random.Generator, lo: float = 0.1, hi: float = 0.95, sat: float = 0.6) -> np.ndarray:
    """(3,) RGB albedo: a random hue with saturation up to ``sat`` and value in [lo, hi]."""
    hue = rng.uniform(0.0, 1.0)
    s = rng.uniform(0.0, sat)
    v = rng.uniform(lo, hi)
    k = (np.array([5.0, 3.0, 1.0]) + hue * 6.0) % 6.0
    rgb = v - v * s * np.clip(np.minimum(k, 4.0 - k), 0.0, 1.0)
    return rgb.astype(np.float32)


def _contrasting(rng: np.random.Generator, base: np.ndarray, min_diff: float = 0.25) -> np.ndarray:
    """A random colour whose mean brightness differs from ``base`` by at least ``min_diff``."""
    for _ in range(32):
        c = random_color(rng, 0.05, 0.95, 0.8)
        if abs(float(c.mean() - base.mean())) >= min_diff:
            return c
    return (1.0 - base).astype(np.float32)


# ----------------------------------------------------------------------------------------------------------------
# noise


def fractal_noise(rng: np.random.Generator, height: int, width: int, beta: float = 2.0,
                  stretch: tuple[float, float] = (1.0, 1.0)) -> np.ndarray:
    """(height, width) float32 periodic noise with a 1/f^beta spectrum, scaled to [0, 1].

    Made in the Fourier domain, so it tiles seamlessly. ``stretch`` (sy, sx) > 1 elongates features (wood grain).
    """
    white = rng.standard_normal((height, width))
    fy = np.fft.fftfreq(height)[:, None] * stretch[0]
    fx = np.fft.rfftfreq(width)[None, :] * stretch[1]
    f = np.sqrt(fx * fx + fy * fy)
    f[0, 0] = 1.0
    spec = np.fft.rfft2(white) / f ** (beta / 2.0)
    spec[0, 0] = 0.0
    out = np.fft.irfft2(spec, s=(height, width))
    out -= out.min()
    out /= max(out.max(), 1e-9)
    return out.astype(np.float32)


def _palette_map(values: np.ndarray, colors: np.ndarray) -> np.ndarray:
    """(h, w) in [0, 1] and (k, 3) colours -> (h, w, 3) piecewise-linear colour ramp."""
    k = len(colors)
    x = values * (k - 1)
    i = np.clip(np.floor(x).astype(np.int64), 0, k - 2)
    a = (x - i)[..., None]
    return (colors[i] * (1 - a) + colors[i + 1] * a).astype(np.float32)


def texture_noise(rng: np.random.Generator, size: int = 256) -> Texture:
    """Distinctive: coloured fractal noise (stone, plaster, fabric)."""
    colors = np.stack([random_color(rng, 0.1, 0.95, 0.8) for _ in range(int(rng.integers(3, 5)))])
    v = fractal_noise(rng, size, size, beta=rng.uniform(1.6, 2.6))
    return make_texture("noise", _palette_map(v, colors))


def texture_wood(rng: np.random.Generator, size: int = 256) -> Texture:
    """Distinctive but low-contrast: grain-like noise stretched along one axis."""
    base = random_color(rng, 0.3, 0.7, 0.5)
    dark = base * rng.uniform(0.55, 0.8)
    v = fractal_noise(rng, size, size, beta=2.2, stretch=(1.0, 8.0))
    rings = 0.5 + 0.5 * np.sin(v * rng.uniform(12.0, 30.0))
    return make_texture("wood", _palette_map(rings.astype(np.float32), np.stack([dark, base])))


def texture_blobs(rng: np.random.Generator, size: int = 512) -> Texture:
    """Distinctive: random coloured ellipses on a noisy background, drawn wrap-around so the texture tiles."""
    bg = random_color(rng, 0.3, 0.9, 0.4)
    img = np.empty((size, size, 3), np.float32)
    img[:] = bg
    img += (fractal_noise(rng, size, size, 2.0)[..., None] - 0.5) * 0.15
    for _ in range(int(rng.integers(25, 60))):
        c = (float(rng.uniform(0, size)), float(rng.uniform(0, size)))
        axes = (float(rng.uniform(4, size / 8)), float(rng.uniform(4, size / 8)))
        angle = float(rng.uniform(0, 180))
        color = tuple(float(x) for x in random_color(rng, 0.0, 1.0, 0.9))
        for dy in (-size, 0, size):
            for dx in (-size, 0, size):
                _ellipse(img, (c[0] + dx, c[1] + dy), axes, angle, color)
    return make_texture("blobs", img)


def _ellipse(img: np.ndarray, center: tuple[float, float], axes: tuple[float, float], angle: float,
             color: tuple[float, ...]) -> None:
    shift = 4  # fixed-point sub-pixel drawing
    s = 1 << shift
    cv2.ellipse(img, (int(round(center[0] * s)), int(round(center[1] * s))),
                (int(round(axes[0] * s)), int(round(axes[1] * s))), angle, 0, 360, color, -1, cv2.LINE_AA, shift)


def texture_poster(rng: np.random.Generator, width: int = 256, height: int = 320) -> Texture:
    """Distinctive, not tiled: a poster of random rectangles, discs, triangles, bars and a border."""
    bg = random_color(rng, 0.5, 1.0, 0.4)
    img = np.empty((height, width, 3), np.float32)
    img[:] = bg
    for _ in range(int(rng.integers(8, 20))):
        color = tuple(float(x) for x in random_color(rng, 0.08, 1.0, 1.0))
        kind = int(rng.integers(0, 4))
        x0, y0 = int(rng.integers(0, width)), int(rng.integers(0, height))
        if kind == 0:
            x1, y1 = x0 + int(rng.integers(10, width // 2)), y0 + int(rng.integers(10, height // 2))
            cv2.rectangle(img, (x0, y0), (x1, y1), color, -1)
        elif kind == 1:
            cv2.circle(img, (x0, y0), int(rng.integers(6, width // 5)), color, -1, cv2.LINE_AA)
        elif kind == 2:
            pts = np.stack([rng.integers(0, width, 3), rng.integers(0, height, 3)], 1).astype(np.int32)
            cv2.fillPoly(img, [pts], color, cv2.LINE_AA)
        else:  # "text" lines: a few short bars in a row
            h = int(rng.integers(3, 8))
            for k in range(int(rng.integers(3, 9))):
                w = int(rng.integers(5, 25))
                cv2.rectangle(img, (x0, y0 + k * 2 * h), (x0 + w * 3, y0 + k * 2 * h + h), color, -1)
    border = tuple(float(x) for x in random_color(rng, 0.08, 0.4, 0.5))
    cv2.rectangle(img, (0, 0), (width - 1, height - 1), border, max(2, width // 40))
    return make_texture("poster", img, wrap=False)


def texture_plain(rng: np.random.Generator, color: np.ndarray | None = None, size: int = 128,
                  amplitude: float = 0.02) -> Texture:
    """Nearly textureless: one colour with ±``amplitude`` smooth noise."""
    color = random_color(rng, 0.25, 0.95, 0.3) if color is None else np.asarray(color, np.float32)
    v = fractal_noise(rng, size, size, beta=2.5) - 0.5
    return make_texture("plain", color[None, None, :] * (1.0 + 2.0 * amplitude * v[..., None]))


# ----------------------------------------------------------------------------------------------------------------
# repetitive patterns: one period (or a few) of a tileable image


def texture_repetitive(rng: np.random.Generator, kind: str, period: int = 64) -> Texture:
    """Repetitive, tiled: one period of ``kind`` (see REPETITIVE_KINDS), ``period`` texels wide."""
    c1 = random_color(rng, 0.15, 0.95, 0.7)
    c2 = _contrasting(rng, c1)
    p = period
    img = np.empty((p, p, 3), np.float32)
    img[:] = c1
    if kind == "checker":
        img[: p // 2, : p // 2] = c2
        img[p // 2:, p // 2:] = c2
    elif kind == "tiles":
        g = max(2, p // 16)  # grout
        img[:] = c2
        img[g:, g:] = c1
    elif kind == "stripes":
        # 2–3 stripes of random widths per period, along u
        n = int(rng.integers(2, 4))
        cuts = np.sort(rng.choice(np.arange(4, p - 4), n - 1, replace=False))
        colors = [c1, c2, _contrasting(rng, c2, 0.15)]
        start = 0
        for k, end in enumerate(list(cuts) + [p]):
            img[:, start:end] = colors[k % len(colors)]
            start = end
    elif kind == "grid":
        w = max(2, p // 12)
        img[:w, :] = c2
        img[:, :w] = c2
    elif kind == "bricks":
        # two brick rows per period, the second offset by half a brick
        m = max(2, p // 16)
        img[:] = c2
        h = p // 2
        img[m:h, m:] = c1
        img[h + m:, : p // 2] = c1
        img[h + m:, p // 2 + m:] = c1
    elif kind == "dots":
        cv2.circle(img, (p // 2, p // 2), p // 4, tuple(float(x) for x in c2), -1, cv2.LINE_AA)
    else:
        raise ValueError(f"unknown repetitive kind {kind!r}")
    return make_texture(kind, img)


# ----------------------------------------------------------------------------------------------------------------
# sampling


def sample_bilinear(image: np.ndarray, s: np.ndarray, t: np.ndarray, wrap: bool) -> np.ndarray:
    """Bilinear lookup of (h, w, 3) ``image`` at texel coordinates (n,) ``s`` (column) and ``t`` (row).

    Texel (0, 0)'s centre is at (0, 0). ``wrap`` tiles, otherwise coordinates are clamped to the edge.
    Returns (n, 3) float32.
    """
    h, w = image.shape[:2]
    s0f = np.floor(s)
    t0f = np.floor(t)
    a = (s - s0f).astype(np.float32)[:, None]
    b = (t - t0f).astype(np.float32)[:, None]
    s0 = s0f.astype(np.int64)
    t0 = t0f.astype(np.int64)
    if wrap:
        s0 %= w
        t0 %= h
        s1 = s0 + 1
        s1[s1 == w] = 0
        t1 = t0 + 1
        t1[t1 == h] = 0
    else:
        s1 = np.clip(s0 + 1, 0, w - 1)
        t1 = np.clip(t0 + 1, 0, h - 1)
        s0 = np.clip(s0, 0, w - 1)
        t0 = np.clip(t0, 0, h - 1)
    flat = image.reshape(-1, 3)
    top = flat[t0 * w + s0] * (1 - a) + flat[t0 * w + s1] * a
    bot = flat[t1 * w + s0] * (1 - a) + flat[t1 * w + s1] * a
    return top * (1 - b) + bot * b


def sample_bilinear_reference(image: np.ndarray, s: float, t: float, wrap: bool) -> np.ndarray:
    """One-point plain-Python bilinear lookup; the oracle for :func:`sample_bilinear`."""
    h, w = image.shape[:2]
    out = np.zeros(3, np.float64)
    i0, j0 = int(np.floor(t)), int(np.floor(s))
    for di in (0, 1):
        for dj in (0, 1):
            wt = (1 - abs(t - (i0 + di))) * (1 - abs(s - (j0 + dj)))
            i, j = i0 + di, j0 + dj
            if wrap:
                i, j = i % h, j % w
            else:
                i, j = min(max(i, 0), h - 1), min(max(j, 0), w - 1)
            out += wt * image[i, j]
    return out


def sample_texture(tex: Texture, s: np.ndarray, t: np.ndarray, level: np.ndarray) -> np.ndarray:
    """Sample ``tex`` at level-0 texel coordinates (n,) s, t using mip level (n,) int per point -> (n, 3)."""
    out = np.empty((s.shape[0], 3), np.float32)
    level = np.clip(level, 0, len(tex.levels) - 1)
    for lv in np.unique(level):
        m = level == lv
        scale = 1.0 / (1 << int(lv))
        # pixel-centre exact: c_L = (c + 0.5) / 2^L - 0.5
        out[m] = sample_bilinear(tex.levels[lv], (s[m] + 0.5) * scale - 0.5, (t[m] + 0.5) * scale - 0.5, tex.wrap)
    return out
