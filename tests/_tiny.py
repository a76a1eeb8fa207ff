"""The tiny teacher configuration the tests share.

Three backbone layers of width 32 with two heads, a 32-wide action head of two heads and the
hashed text encoder (no optional package), at the default 84-pixel image. Tests take it as the
``tiny_config`` fixture (``tests/conftest.py``), or call :func:`tiny_vla_config` where a fixture
cannot be used (module level, ``pytest.mark.parametrize``), with the fields a test changes as
keyword arguments::

    from _tiny import tiny_vla_config

    CFG = tiny_vla_config(image_size=32)
"""

from __future__ import annotations

from typing import Any

from ac2vla_rl.models import VLAConfig

__all__ = ["TINY", "tiny_vla_config"]

#: the tiny configuration's fields (the others are :class:`VLAConfig`'s defaults)
TINY: dict[str, Any] = dict(
    d_model=32, n_heads=2, n_layers=3, head_width=32, head_heads=2, text_encoder="hashed"
)


def tiny_vla_config(**overrides: Any) -> VLAConfig:
    """A new tiny :class:`VLAConfig`, ``overrides`` replacing its fields."""
    return VLAConfig(**{**TINY, **overrides})
