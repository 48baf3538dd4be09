"""Ground textures per terrain class: procedural ones, scikit-image's CC0 photos, or a user's folder.

All textures are square (size, size, 3) uint8 RGB and tile seamlessly (the renderer wraps them
around the world). Convention: texel [row, col] covers world origin + (col, row) * texture_m, as
in `vrlpap_jax.synthetic`. The embedded default needs no data files: procedural patterns built
from periodic noise, and the photos scikit-image ships (`skimage.data.grass()`, `gravel()`,
`brick()`, public domain), coloured and made seamless.

`texture_from_folder` tiles a folder of top-down photos with random quarter turns and flips
(`--terrain NAME=FOLDER`); `parse_assignments` parses such `NAME=VALUE` flags.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from pathlib import Path

import cv2
import numpy as np

from vrlpap_jax.errors import VrlpapError
from vrlpap_jax.io.images import read_image

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")

# World metres covered by one full scikit-image photo (512 px): a judgement from what they show
# (grass blades, ~2 cm gravel stones, ~6 x 25 cm bricks).
PHOTO_M = {"grass": 0.64, "gravel": 0.64, "brick": 1.28}


class TextureError(VrlpapError):
    """A terrain texture that cannot be built (missing or empty folder, undecodable photo)."""


# --------------------------------------------------------------------------- building blocks


def periodic_noise(rng: np.random.Generator, size: int, scale_px: float) -> np.ndarray:
    """(size, size) zero-mean, unit-std noise with features of about `scale_px` texels.

    Low-pass filtered white noise in the Fourier domain, so it tiles seamlessly.
    """
    white = rng.normal(size=(size, size))
    fy, fx = np.fft.fftfreq(size), np.fft.rfftfreq(size)
    r2 = fy[:, None] ** 2 + fx[None, :] ** 2
    smooth = np.fft.irfft2(np.fft.rfft2(white) * np.exp(-r2 * (np.pi * scale_px) ** 2), s=(size, size))
    smooth -= smooth.mean()
    return smooth / max(smooth.std(), 1e-12)


def colourise(grey: np.ndarray, dark_rgb, light_rgb) -> np.ndarray:
    """Grey values in [0, 1] (H, W) -> RGB float (H, W, 3) on the line from dark to light."""
    g = np.clip(grey, 0.0, 1.0)[..., None]
    return (1 - g) * np.asarray(dark_rgb, float) + g * np.asarray(light_rgb, float)


def make_seamless(image: np.ndarray) -> np.ndarray:
    """Blends an image with its half-period shift so that opposite edges match (tileable).

    A smooth window weights the original in the middle and the shifted copy at the borders,
    where the shifted copy is continuous across the wrap.
    """
    img = np.asarray(image, dtype=float)
    h, w = img.shape[:2]
    shifted = np.roll(img, (h // 2, w // 2), axis=(0, 1))
    wy = np.sin(np.pi * (np.arange(h) + 0.5) / h) ** 2
    wx = np.sin(np.pi * (np.arange(w) + 0.5) / w) ** 2
    weight = np.outer(wy, wx)
    if img.ndim == 3:
        weight = weight[..., None]
    return weight * img + (1 - weight) * shifted


def _to_uint8(rgb: np.ndarray) -> np.ndarray:
    return np.clip(np.round(rgb), 0, 255).astype(np.uint8)


def _blocks(size: int, block_w: int, block_h: int, stagger: bool):
    """Integer block ids and distance-to-joint (texels) of a running bond of blocks."""
    i, j = np.mgrid[0:size, 0:size]
    row = i // block_h
    shift = (row % 2) * (block_w // 2) if stagger else 0
    jj = (j + shift) % size
    col = jj // block_w
    edge = np.minimum.reduce([i % block_h, block_h - 1 - i % block_h, jj % block_w, block_w - 1 - jj % block_w])
    return row * (size // block_w + 1) + col, edge


def _per_block(rng: np.random.Generator, ids: np.ndarray, std: float) -> np.ndarray:
    values = rng.normal(0.0, std, ids.max() + 1)
    return values[ids]


# --------------------------------------------------------------------------- procedural


def _pavers(rng, n):
    ids, edge = _blocks(n, 32, 16, stagger=True)  # 32 x 16 cm concrete pavers, running bond
    tone = 150 + _per_block(rng, ids, 14) + 6 * periodic_noise(rng, n, 1.5)
    rgb = colourise(tone / 255, (0, 0, 0), (255, 245, 225))
    rgb *= np.where(edge < 1, 0.45, 1.0)[..., None]
    return rgb


def _concrete(rng, n):
    _, edge = _blocks(n, 128, 128, stagger=False)  # 1.28 m slabs with saw-cut joints
    tone = 185 + 5 * periodic_noise(rng, n, 1.0) + 8 * periodic_noise(rng, n, 24.0)
    rgb = colourise(tone / 255, (0, 0, 0), (250, 250, 246))
    rgb *= np.where(edge < 1, 0.6, 1.0)[..., None]
    return rgb


def _brick(rng, n):
    ids, edge = _blocks(n, 24 if n % 24 == 0 else 32, 8, stagger=True)
    tone = 0.55 + _per_block(rng, ids, 0.07) + 0.04 * periodic_noise(rng, n, 1.0)
    rgb = colourise(tone, (60, 15, 10), (220, 95, 70))
    mortar = colourise(0.5 + 0.05 * periodic_noise(rng, n, 1.0), (120, 115, 105), (220, 215, 205))
    return np.where((edge < 1)[..., None], mortar, rgb)


def _grass(rng, n):
    blades = periodic_noise(rng, n, 0.7)
    clumps = periodic_noise(rng, n, 12.0)
    g = 0.5 + 0.18 * blades + 0.12 * clumps
    return colourise(g, (15, 45, 10), (125, 185, 70))


def _mulch(rng, n):
    chips = periodic_noise(rng, n, 1.5)
    streak = periodic_noise(rng, n, 3.0)
    g = 0.45 + 0.2 * chips + 0.1 * streak
    return colourise(g, (35, 15, 5), (165, 90, 45))


def _flowers(rng, n):
    base = _grass(rng, n) * 0.85
    blobs = periodic_noise(rng, n, 2.0)
    which = periodic_noise(rng, n, 10.0)
    colours = np.array([[230, 40, 60], [250, 210, 40], [170, 80, 200], [250, 250, 245]], float)
    idx = np.digitize(which, [-0.7, 0.0, 0.7])
    petals = colours[idx]
    mask = (blobs > 1.1)[..., None]
    return np.where(mask, petals, base)


def _shrubs(rng, n):
    leaves = periodic_noise(rng, n, 2.5)
    bush = periodic_noise(rng, n, 18.0)
    g = 0.4 + 0.2 * leaves + 0.2 * bush
    return colourise(g, (5, 25, 8), (70, 125, 45))


def _dirt(rng, n):
    grain = periodic_noise(rng, n, 0.8)
    tone = periodic_noise(rng, n, 20.0)
    pebbles = periodic_noise(rng, n, 1.2) > 2.0
    g = 0.55 + 0.08 * grain + 0.1 * tone
    rgb = colourise(g, (70, 45, 25), (205, 165, 115))
    return np.where(pebbles[..., None], rgb * 0.7, rgb)


def _mud(rng, n):
    g = 0.35 + 0.07 * periodic_noise(rng, n, 6.0) + 0.04 * periodic_noise(rng, n, 1.0)
    rgb = colourise(g, (20, 12, 6), (130, 95, 60))
    sheen = np.clip(periodic_noise(rng, n, 4.0) - 1.6, 0.0, None)
    return rgb + 60 * sheen[..., None]


def _gravel(rng, n):
    stones = periodic_noise(rng, n, 1.8)
    g = 0.55 + 0.25 * np.tanh(1.5 * stones) + 0.05 * periodic_noise(rng, n, 0.6)
    return colourise(g, (45, 45, 50), (215, 210, 200))


PROCEDURAL: dict[str, Callable[[np.random.Generator, int], np.ndarray]] = {
    "pavers": _pavers,
    "concrete": _concrete,
    "brick": _brick,
    "grass": _grass,
    "mulch": _mulch,
    "flowers": _flowers,
    "shrubs": _shrubs,
    "dirt": _dirt,
    "mud": _mud,
    "novel": _gravel,
    "gravel": _gravel,
}

# Which scikit-image photo is the default for a class, and the colours its grey values map to.
PHOTO_DEFAULTS: dict[str, tuple[str, tuple, tuple]] = {
    "grass": ("grass", (10, 40, 8), (140, 195, 80)),
    "brick": ("brick", (70, 20, 12), (215, 120, 95)),
    "novel": ("gravel", (40, 42, 48), (225, 220, 205)),
}


def procedural_texture(class_name: str, size: int = 256, seed: int = 0) -> np.ndarray:
    """(size, size, 3) uint8 tileable procedural texture for a known class name (1 texel ~ 1 cm)."""
    if class_name not in PROCEDURAL:
        raise TextureError(f"no procedural texture for terrain class {class_name!r} "
                           f"(known: {', '.join(sorted(PROCEDURAL))})")
    rng = np.random.default_rng([seed, _stable_hash(class_name)])
    return _to_uint8(PROCEDURAL[class_name](rng, size))


def photo_sample(grey: np.ndarray, seed: int) -> tuple[np.ndarray, float]:
    """A sample of a photo (H, W) for texture seed != 0, and the share of the photo's side it spans.

    Even seeds take a square from the top half of the photo, odd seeds from the bottom half, so
    worlds of even and odd texture seeds never share a photo pixel (training worlds and
    evaluation worlds see other samples of a class); the column offset, a quarter turn and a
    flip come from the seed.
    """
    rng = np.random.default_rng([seed, 4211])
    h, w = grey.shape[:2]
    side = min(h // 2, w)
    top = 0 if seed % 2 == 0 else h - side
    left = int(rng.integers(w - side + 1))
    crop = np.rot90(grey[top:top + side, left:left + side], k=int(rng.integers(4)))
    return np.ascontiguousarray(crop[:, ::-1] if rng.integers(2) else crop), side / h


def photo_texture(photo: str, size: int = 256, texture_m: float = 0.01,
                  dark_rgb=(0, 0, 0), light_rgb=(255, 255, 255), seed: int = 0) -> np.ndarray:
    """A scikit-image photo ("grass", "gravel", "brick") as a tileable coloured texture.

    The photo (seed 0: all of it; else `photo_sample`) is made seamless, resized so that the whole
    photo would cover `PHOTO_M[photo]` metres at `texture_m` metres per texel, and tiled to
    (size, size, 3) uint8.
    """
    import skimage.data

    grey = getattr(skimage.data, photo)().astype(float) / 255.0
    span = 1.0
    if seed:
        grey, span = photo_sample(grey, seed)
    grey = make_seamless(grey)
    px = max(4, round(PHOTO_M[photo] * span / texture_m))
    grey = _resize_wrap(grey, px)
    # Stretch contrast so that the colour endpoints are reached.
    lo, hi = np.percentile(grey, [1, 99])
    grey = (grey - lo) / max(hi - lo, 1e-6)
    rgb = colourise(grey, dark_rgb, light_rgb)
    reps = -(-size // px)
    return _to_uint8(np.tile(rgb, (reps, reps, 1))[:size, :size])


def default_texture(class_name: str, size: int = 256, texture_m: float = 0.01, seed: int = 0) -> np.ndarray:
    """The embedded default texture of a class: a scikit-image photo where one fits, else procedural."""
    if class_name in PHOTO_DEFAULTS:
        photo, dark, light = PHOTO_DEFAULTS[class_name]
        return photo_texture(photo, size, texture_m, dark, light, seed)
    return procedural_texture(class_name, size, seed)


def _resize_wrap(image: np.ndarray, px: int) -> np.ndarray:
    """Area-resize a tileable image to (px, px), keeping it tileable."""
    return cv2.resize(image.astype(np.float32), (px, px), interpolation=cv2.INTER_AREA).astype(float)


def _stable_hash(text: str) -> int:
    """A hash of a string that is the same in every process (Python's hash() is salted)."""
    return int.from_bytes(text.encode()[:8].ljust(8, b"\0"), "little") ^ len(text)


# --------------------------------------------------------------------------- from a folder


def list_images(folder: str | os.PathLike) -> list[Path]:
    """Image files directly in `folder`, sorted; raises TextureError for a missing or empty folder."""
    path = Path(folder)
    if not path.exists():
        raise TextureError(f"{path}: texture folder not found")
    if not path.is_dir():
        raise TextureError(f"{path}: expected a folder of top-down terrain photos, got a file")
    files = sorted(p for p in path.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise TextureError(f"{path}: texture folder has no images (expected {', '.join(IMAGE_SUFFIXES)} files)")
    return files


def texture_from_folder(folder: str | os.PathLike, size: int = 256, seed: int = 0,
                        patch_px: int = 64) -> np.ndarray:
    """(size, size, 3) uint8 texture tiled from a folder of top-down terrain photos.

    Each photo is centre-cropped to a square and resized to patch_px x patch_px texels (so a
    photo covers patch_px * texture_m metres); the size x size texture is filled with a grid of
    randomly chosen photos, each turned by a random multiple of 90 degrees and randomly flipped.
    size must be a multiple of patch_px, so the texture still tiles on a patch grid.
    Raises TextureError naming the folder or file on any problem.
    """
    if size % patch_px:
        raise TextureError(f"texture size {size} must be a multiple of the photo patch size {patch_px}")
    files = list_images(folder)
    patches = []
    for f in files:
        try:
            rgb = read_image(f)
        except VrlpapError as e:
            raise TextureError(f"{f}: cannot decode this terrain photo (not an image OpenCV reads)") from e
        h, w = rgb.shape[:2]
        s = min(h, w)
        crop = rgb[(h - s) // 2:(h - s) // 2 + s, (w - s) // 2:(w - s) // 2 + s]
        patches.append(cv2.resize(crop, (patch_px, patch_px), interpolation=cv2.INTER_AREA))
    rng = np.random.default_rng(seed)
    n = size // patch_px
    rows = []
    for _ in range(n):
        row = []
        for _ in range(n):
            p = np.rot90(patches[rng.integers(len(patches))], k=int(rng.integers(4)))
            if rng.integers(2):
                p = p[:, ::-1]
            row.append(p)
        rows.append(np.concatenate(row, axis=1))
    return np.ascontiguousarray(np.concatenate(rows, axis=0))


# --------------------------------------------------------------------------- mip pyramids


def mip_levels(size: int) -> int:
    """Number of mip levels of a size x size texture down to 1 x 1 (size a power of two)."""
    return int(np.log2(size)) + 1


def build_mips(textures: np.ndarray) -> np.ndarray:
    """Packs the mip pyramids of (C, T, T, 3) uint8 textures into one (C, M, 3) uint8 array.

    T must be a power of two. Level l is (T >> l) x (T >> l), the 2 x 2 box average of level
    l - 1 (the textures tile, so no border handling is needed), stored row-major from offset
    `mip_offsets(T)[l]`; M = sum over levels of (T >> l)^2.
    """
    textures = np.asarray(textures)
    C, T = textures.shape[0], textures.shape[1]
    if T & (T - 1) or textures.shape[2] != T:
        raise TextureError(f"textures must be square with a power-of-two side, got {textures.shape[1:3]}")
    level = textures.astype(np.float64)
    packed = [np.round(level).reshape(C, -1, 3)]
    while level.shape[1] > 1:
        level = 0.25 * (level[:, 0::2, 0::2] + level[:, 1::2, 0::2] + level[:, 0::2, 1::2] + level[:, 1::2, 1::2])
        packed.append(np.round(level).reshape(C, -1, 3))
    return np.clip(np.concatenate(packed, axis=1), 0, 255).astype(np.uint8)


def mip_offsets(size: int) -> np.ndarray:
    """(levels,) int32 start of each level in the packed array of `build_mips`."""
    sizes = [(size >> level) ** 2 for level in range(mip_levels(size))]
    return np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int32)


# --------------------------------------------------------------------------- CLI helpers


def parse_assignments(items: Sequence[str], flag: str = "--terrain", value_type: type = str,
                      known_names: Sequence[str] | None = None) -> dict:
    """Parses repeated `NAME=VALUE` flags into {NAME: VALUE}.

    value_type converts the value (str for folders, float for costs); known_names, if given,
    restricts NAME. Raises VrlpapError naming the flag and the bad item.
    """
    out = {}
    for item in items:
        name, sep, value = str(item).partition("=")
        name, value = name.strip(), value.strip()
        if not sep or not name or not value:
            raise VrlpapError(f"{flag} {item!r}: expected NAME=VALUE, e.g. {flag} grass=" +
                              ("photos/grass" if value_type is str else "2.5"))
        if known_names is not None and name not in known_names:
            raise VrlpapError(f"{flag} {item!r}: unknown terrain class {name!r} "
                              f"(this world has: {', '.join(known_names)})")
        if name in out:
            raise VrlpapError(f"{flag} {item!r}: class {name!r} given twice")
        try:
            converted = value_type(value)
        except ValueError as e:
            raise VrlpapError(f"{flag} {item!r}: value {value!r} is not a valid {value_type.__name__}") from e
        if value_type is float and not np.isfinite(converted):
            raise VrlpapError(f"{flag} {item!r}: value must be finite")
        out[name] = converted
    return out
