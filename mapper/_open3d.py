"""Import Open3D on machines that lack the system libusb.

Open3D's Linux wheels link ``libusb-1.0.so.0`` although mapping never touches USB. Fresh
machines often lack it, so we load the copy shipped in the ``libusb-package`` wheel with
``RTLD_GLOBAL`` first; the dynamic loader then resolves Open3D's dependency against it.
Every module imports Open3D as ``from mapper._open3d import o3d``.
"""

import ctypes
import sys


def _preload_libusb() -> None:
    if not sys.platform.startswith("linux"):
        return
    try:
        ctypes.CDLL("libusb-1.0.so.0", mode=ctypes.RTLD_GLOBAL)
        return
    except OSError:
        pass
    import libusb_package

    path = libusb_package.get_library_path()
    if path is None:
        raise ImportError(
            "libusb-1.0 is missing and the libusb-package wheel has no copy for this platform; "
            "install libusb-1.0 with the system package manager"
        )
    ctypes.CDLL(str(path), mode=ctypes.RTLD_GLOBAL)


_preload_libusb()

import open3d as o3d  # noqa: E402

__all__ = ["o3d"]
