"""The errors smcjax raises for bad input (the ``smcjax`` command maps only these to exit status 2).

``SmcjaxError`` is the root; ``ConfigError`` (also a ``ValueError``, so existing ``except
ValueError`` code keeps working) marks input that is out of range, contradictory or unknown, and
its message names the parameter and what is allowed.  Anything else escaping the library is a
bug and keeps its traceback.
"""

from __future__ import annotations


class SmcjaxError(Exception):
    """Base class of every error smcjax raises on purpose."""


class ConfigError(SmcjaxError, ValueError):
    """Bad input: a parameter out of its range, contradictory options, an unknown name."""


__all__ = ["ConfigError", "SmcjaxError"]
