"""Which asyncio event loop runs the daemon.

uvloop (libuv) wakes from another thread's ``call_soon_threadsafe`` markedly faster than the
standard selector loop, and every zenoh sample reaches asyncio that way, so the daemon uses it when
installed. ``GAZESERVE_LOOP=asyncio`` forces the standard loop; ``gazeserve bench bus`` measures both.
"""

from __future__ import annotations

import asyncio
import importlib.util
import os
from collections.abc import Coroutine
from typing import Any, TypeVar

T = TypeVar("T")


def available_loops() -> list[str]:
    """``asyncio`` and, when installed, ``uvloop``."""
    return ["asyncio"] + (["uvloop"] if importlib.util.find_spec("uvloop") else [])


def default_loop() -> str:
    choice = os.environ.get("GAZESERVE_LOOP", "").strip().lower()
    if choice in ("asyncio", "uvloop"):
        return choice
    return available_loops()[-1]


def run(coro: Coroutine[Any, Any, T], loop: str | None = None) -> T:
    """``asyncio.run`` on the chosen loop (default: :func:`default_loop`)."""
    kind = loop or default_loop()
    if kind == "uvloop":
        import uvloop

        with asyncio.Runner(loop_factory=uvloop.new_event_loop) as runner:
            return runner.run(coro)
    return asyncio.run(coro)
