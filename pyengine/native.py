"""The Rust extension's functions, looked up where a fast path may use them."""

from __future__ import annotations


def native_function(name: str):
    """``pyengine._native.<name>``, or None where the extension is not built or lacks it (an
    older build): the caller then takes its numpy reference path."""
    try:
        from . import _native
    except ImportError:
        return None
    return getattr(_native, name, None)
