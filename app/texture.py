"""A deterministic, tissue-like texture for the emulated endoscope, with green fiducials.

The image is pinkish-red parenchyma (multi-scale smooth noise), darker vessel-like streaks and
small green dots and crosses like the fiducials of the paper's phantom. It is band-limited on
purpose: pybullet's TinyRenderer samples textures point-wise (nearest texel, no mip-maps), so
detail finer than about two texels would alias differently in the two eyes and bias stereo.

Run ``python -m app.texture [PATH]`` to (re)write ``assets/textures/tissue.png``.
"""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np

SIZE = 2048  # texels per side; over the scene's ~80 mm of tissue one texel is ~0.04 mm
SEED = 20240611

#: Fiducial colour (RGB, 0..255): saturated green, far from every tissue colour.
FIDUCIAL_RGB = (40, 205, 60)


def _smooth_noise(rng: np.random.Generator, size: int, sigma: float) -> np.ndarray:
    """White noise low-passed with a Gaussian of ``sigma`` texels, unit std: (size, size).

    The filter is applied in the Fourier domain, so the noise wraps around (tileable) and the
    cost does not grow with ``sigma``.
    """
    noise = rng.standard_normal((size, size))
    fy = np.fft.fftfreq(size)[:, None]
    fx = np.fft.rfftfreq(size)[None, :]
    transfer = np.exp(-2.0 * (np.pi * sigma) ** 2 * (fx**2 + fy**2))
    out = np.fft.irfft2(np.fft.rfft2(noise) * transfer, s=(size, size))
    return ((out - out.mean()) / (out.std() + 1e-12)).astype(np.float32)


def _vessel_mask(rng: np.random.Generator, size: int, k: float) -> np.ndarray:
    """Darkening strength of the vessel network in [0, 1]: (size, size) float32.

    Each vessel is a smooth random walk (its heading drifts slowly), drawn as a polyline whose
    width tapers, with a few thinner branches leaving it. ``k`` scales every length (given in
    texels of a 1024-texel texture), so the look does not depend on ``size``.
    """
    mask = np.zeros((size, size), np.float32)

    def draw(start: np.ndarray, heading: float, length: int, width: float, depth: int) -> None:
        pts = [start.copy()]
        turn = 0.0
        pos = start.copy()
        for _ in range(length):
            turn = 0.85 * turn + rng.normal(0.0, 0.06)
            heading += turn
            pos = pos + 4.0 * k * np.array([np.cos(heading), np.sin(heading)])
            pts.append(pos.copy())
        pts_i = np.round(np.array(pts) * 16).astype(np.int32)  # 4 fractional bits
        n = len(pts_i)
        for i in range(0, n - 1, 4):  # draw in short segments so the width can taper
            w = max(1, round(k * width * (1.0 - 0.6 * i / n)))
            seg = pts_i[i : i + 5].reshape(-1, 1, 2)
            strength = 0.55 + 0.45 * min(1.0, width / 6.0)
            cv2.polylines(mask, [seg], False, strength, w, cv2.LINE_AA, shift=4)
        if depth > 0:
            for _ in range(rng.integers(1, 4)):
                at = int(rng.integers(len(pts) // 5, max(len(pts) // 5 + 1, 4 * len(pts) // 5)))
                side = rng.choice([-1.0, 1.0])
                draw(
                    pts[at],
                    heading + side * rng.uniform(0.5, 1.1),
                    length // 2,
                    width * 0.55,
                    depth - 1,
                )

    for _ in range(9):  # large vessels crossing the field
        start = rng.uniform(0, size, 2)
        draw(start, rng.uniform(0, 2 * np.pi), int(rng.integers(80, 160)), rng.uniform(5, 9), 2)
    for _ in range(40):  # capillary-like short streaks
        start = rng.uniform(0, size, 2)
        draw(start, rng.uniform(0, 2 * np.pi), int(rng.integers(15, 45)), rng.uniform(1.5, 3), 0)
    # Soft edges a couple of texels wide, so point sampling sees a smooth profile.
    return np.clip(cv2.GaussianBlur(mask, (0, 0), 1.6 * k), 0.0, 1.0)


def _fiducials(rng: np.random.Generator, size: int, k: float) -> np.ndarray:
    """Coverage of the green fiducials in [0, 1]: (size, size) float32.

    Dots and crosses sit on a jittered 6 x 6 grid, so they spread over the whole field of view.
    """
    mask = np.zeros((size, size), np.float32)
    cells = 6
    pitch = size / cells
    for i in range(cells):
        for j in range(cells):
            c = (np.array([i, j]) + 0.5 + rng.uniform(-0.25, 0.25, 2)) * pitch
            centre = tuple(int(v) for v in np.round(c * 16))
            if (i + j) % 3 == 2:
                arm = round(rng.uniform(10, 14) * k * 16)
                for dx, dy in ((arm, 0), (0, arm)):
                    p0 = (centre[0] - dx, centre[1] - dy)
                    p1 = (centre[0] + dx, centre[1] + dy)
                    cv2.line(mask, p0, p1, 1.0, round(4 * k), cv2.LINE_AA, shift=4)
            else:
                radius = round(rng.uniform(6, 9) * k * 16)
                cv2.circle(mask, centre, radius, 1.0, -1, cv2.LINE_AA, shift=4)
    return np.clip(cv2.GaussianBlur(mask, (0, 0), 1.0 * k), 0.0, 1.0)


def make_texture(size: int = SIZE, seed: int = SEED) -> np.ndarray:
    """The tissue texture as RGB: (size, size, 3) uint8; the same for the same arguments."""
    if not isinstance(size, int) or size < 64:
        raise ValueError(f"texture size should be an integer >= 64 texels but got {size!r}")
    rng = np.random.default_rng(seed)
    k = size / 1024  # lengths below are in texels of a 1024-texel texture
    # Multi-scale noise: coarse blotches set the hue, finer octaves give the matcher texture at
    # every scale from ~0.2 mm (3 texels) to ~5 mm.
    coarse = 0.6 * _smooth_noise(rng, size, 64 * k) + 0.4 * _smooth_noise(rng, size, 24 * k)
    detail = (
        0.40 * _smooth_noise(rng, size, 10 * k)
        + 0.35 * _smooth_noise(rng, size, 4.5 * k)
        + 0.30 * _smooth_noise(rng, size, 2.2 * k)
    )
    pale = np.array([214.0, 132.0, 126.0], np.float32)  # pink mucosa
    deep = np.array([168.0, 58.0, 62.0], np.float32)  # darker red
    mix = np.clip(0.5 + 0.28 * coarse, 0.0, 1.0)[..., None]
    rgb = pale * (1 - mix) + deep * mix
    rgb *= (1.0 + 0.13 * detail)[..., None]
    # Fat-like yellowish spots at low contrast.
    fat = np.clip(_smooth_noise(rng, size, 14 * k) - 1.6, 0.0, 1.0)[..., None]
    rgb = rgb * (1 - 0.5 * fat) + np.array([225.0, 185.0, 130.0], np.float32) * 0.5 * fat

    vessels = _vessel_mask(rng, size, k)[..., None]
    vessel_rgb = np.array([105.0, 18.0, 32.0], np.float32)
    rgb = rgb * (1 - 0.75 * vessels) + vessel_rgb * 0.75 * vessels

    fid = _fiducials(rng, size, k)[..., None]
    rgb = rgb * (1 - fid) + np.array(FIDUCIAL_RGB, np.float32) * fid
    return np.clip(np.round(rgb), 0, 255).astype(np.uint8)


def write_texture(path: str | Path) -> Path:
    """Writes the texture as a PNG at ``path`` (parent folders created); returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    bgr = cv2.cvtColor(make_texture(), cv2.COLOR_RGB2BGR)
    if not cv2.imwrite(str(path), bgr, [cv2.IMWRITE_PNG_COMPRESSION, 9]):
        raise OSError(f"could not write the texture PNG to {path}")
    return path


def default_path() -> Path:
    """``assets/textures/tissue.png`` in this checkout (or installed package)."""
    from app.assets import assets_dir

    return assets_dir() / "textures" / "tissue.png"


def main(argv: list[str] | None = None) -> None:
    """Entry point of ``python -m app.texture [PATH]``."""
    argv = sys.argv[1:] if argv is None else argv
    out = write_texture(argv[0] if argv else default_path())
    print(f"wrote {out} ({out.stat().st_size / 1e6:.2f} MB)")


if __name__ == "__main__":
    main()
