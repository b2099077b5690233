"""derain: clear vision for autonomous vehicles in rain.

The Rust engine (``derain._native``) is re-exported here when it has been built, so that
``from derain import Pipeline`` runs the very code the service runs.
"""

__version__ = "0.1.0"

try:  # the native module is built by maturin; pure-Python parts work without it
    from derain._native import *  # noqa: F401,F403
except ImportError:  # pragma: no cover - only before the first build
    pass
