"""A fault's frame name checked against the DBC (the `frames` and `timing` families' checks share it).

Its own module, not the package's `__init__`, which imports every family: a family importing it back
from there would be an import circle (tests/test_import_graph.py).
"""

from __future__ import annotations

from hil.bus.codec import Codec, FrameError
from hil.errors import ConfigError


def check_frame_name(key: str, name: str, codec: Codec) -> None:
    try:
        codec.frame_id(name)
    except FrameError:
        raise ConfigError(key, f"unknown frame {name!r}; known: the DBC's "
                               f"({', '.join(codec.names()[:6])}, ...)") from None
