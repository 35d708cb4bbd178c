"""Where the robot model, meshes and textures live, in a wheel and in a source checkout."""

from __future__ import annotations

from pathlib import Path

_PACKAGED = Path(__file__).resolve().parent / "assets"
_SOURCE = Path(__file__).resolve().parent.parent / "assets"


def assets_dir() -> Path:
    """The assets folder: ``app/assets`` inside an installed wheel, ``assets/`` in a checkout."""
    for candidate in (_PACKAGED, _SOURCE):
        if (candidate / "urdf").is_dir():
            return candidate
    raise FileNotFoundError(
        f"robot assets not found in {_PACKAGED} or {_SOURCE}; reinstall the package"
    )


def asset(*parts: str) -> Path:
    """Path of one asset, e.g. ``asset("urdf", "psm.urdf")``; raises if it is missing."""
    path = assets_dir().joinpath(*parts)
    if not path.exists():
        raise FileNotFoundError(f"asset {'/'.join(parts)} not found at {path}")
    return path
