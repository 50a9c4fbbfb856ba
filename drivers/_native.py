"""Loading a vendor C library with ctypes, with one clear error when it is not there."""

from __future__ import annotations

import ctypes

from .base import DriverError


def load_library(driver: str, device: str, library: str, package_hint: str) -> ctypes.CDLL:
    """dlopen ``library`` or raise DriverError naming the driver, the device and how to get it."""
    try:
        return ctypes.CDLL(library)
    except OSError as e:
        raise DriverError(f"{driver}: {device}: cannot load {library} ({e}); {package_hint}") from None


def bind(lib: ctypes.CDLL, driver: str, library: str, name: str, restype, argtypes) -> ctypes._CFuncPtr:
    """One exported function with its C signature, or a DriverError if the library lacks it."""
    try:
        fn = getattr(lib, name)
    except AttributeError:
        raise DriverError(f"{driver}: {library} does not export {name}: not the expected library or version") from None
    fn.restype = restype
    fn.argtypes = argtypes
    return fn
