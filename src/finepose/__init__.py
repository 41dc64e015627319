"""finepose: camera-guided micrometre positioning of robot-held samples.

The stable entry points are re-exported here::

    from finepose import register_markers, RegistrationError
"""

from __future__ import annotations

__version__ = "0.1.0"

from .errors import FineposeError, RegistrationError

__all__ = ["__version__", "FineposeError", "RegistrationError", "RegistrationResult", "register_markers"]


def __getattr__(name):
    # Lazy so that ``import finepose`` (and the CLI) stays fast.
    if name in ("register_markers", "RegistrationResult"):
        from . import registration

        return getattr(registration, name)
    raise AttributeError(f"module 'finepose' has no attribute {name!r}")
