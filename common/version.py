"""The one place the package's version is read from (the installed distribution's metadata)."""

from __future__ import annotations

from importlib import metadata

try:
    __version__: str = metadata.version("nabrt")
except metadata.PackageNotFoundError:  # a source tree on sys.path without an install
    __version__ = "0+unknown"
