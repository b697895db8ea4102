"""nabrt: negotiation-aware backward-reachability safety verification for self-driving cars."""

from nabrt._version import __version__

__all__ = ["__version__"]
