"""Import open3d even where the system lacks libusb-1.0, which open3d links against."""

from __future__ import annotations

import ctypes


def _preload_libusb() -> None:
    try:
        ctypes.CDLL("libusb-1.0.so.0", mode=ctypes.RTLD_GLOBAL)
        return
    except OSError:
        pass
    import libusb_package  # ships the shared library inside the wheel

    path = libusb_package.get_library_path()
    if path is None:
        raise ImportError("libusb-1.0 is missing and libusb-package has no copy for this platform")
    ctypes.CDLL(str(path), mode=ctypes.RTLD_GLOBAL)


_preload_libusb()

import open3d as o3d  # noqa: E402

__all__ = ["o3d"]
