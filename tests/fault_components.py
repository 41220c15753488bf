"""Components that misbehave on purpose, for the supervisor's fault tests.

Importable by the test process and by a daemon subprocess (``python tests/fault_components.py CONFIG``
registers them and runs ``gazeserve run CONFIG``)."""

from __future__ import annotations

import asyncio
import sys
import time
from pathlib import Path

from pydantic import Field

from gazeserve import registry, topics
from gazeserve.component import Component, ComponentConfig, Context
from gazeserve.messages import GazeSample


class Ticker(Component):
    """Publishes a gaze sample on gaze/<name> at ``rate_hz``; appends a line to ``finally_file`` on exit."""

    class Config(ComponentConfig):
        rate_hz: float = 50.0
        finally_file: str | None = None

    config: Config

    async def run(self, ctx: Context) -> None:
        try:
            async for t in ctx.ticker(self.config.rate_hz):
                ctx.publish(topics.gaze(ctx.name), GazeSample(t=t, device=ctx.name, x=0.5, y=0.5))
        finally:
            if self.config.finally_file:
                with open(self.config.finally_file, "a") as f:  # noqa: ASYNC230
                    f.write(f"{ctx.name}\n")


class Crasher(Component):
    """Raises after ``after_s``."""

    class Config(ComponentConfig):
        after_s: float = 0.05

    config: Config

    async def run(self, ctx: Context) -> None:
        await ctx.sleep(self.config.after_s)
        raise RuntimeError("boom")


class Hanger(Component):
    """Beats for ``beat_s``, then awaits something that never happens, outside the bus."""

    class Config(ComponentConfig):
        beat_s: float = 0.1

    config: Config

    async def run(self, ctx: Context) -> None:
        await ctx.sleep(self.config.beat_s)
        await asyncio.Event().wait()  # a bug: waits forever without telling anyone


class Blocker(Component):
    """Blocks the whole event loop with synchronous code, once per ``every`` starts."""

    starts = 0

    class Config(ComponentConfig):
        block_s: float = 30.0
        when: str = Field(default="first", description="'first' start only, or 'always'")

    config: Config

    async def run(self, ctx: Context) -> None:
        Blocker.starts += 1
        await ctx.sleep(0.1)
        if self.config.when == "always" or Blocker.starts == 1:
            time.sleep(self.config.block_s)  # noqa: ASYNC251 - never do this: it freezes every component
        while True:
            await ctx.sleep(0.05)


class Stubborn(Component):
    """Waits on the bus forever (a legitimate wait: never flagged as hung)."""

    async def run(self, ctx: Context) -> None:
        sub = ctx.subscribe(topics.gaze("nobody"))
        await sub.recv()


def register_all() -> None:
    for name, cls in {
        "test-ticker": Ticker,
        "test-crasher": Crasher,
        "test-hanger": Hanger,
        "test-blocker": Blocker,
        "test-stubborn": Stubborn,
    }.items():
        registry.register(name, cls)


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    register_all()
    from gazeserve.cli import main

    sys.exit(main(["run", "--no-view", *sys.argv[1:]]))


class BadInit(Component):
    """Raises in its constructor, like a component whose model file is missing."""

    def __init__(self, config: ComponentConfig | None = None) -> None:
        super().__init__(config)
        raise FileNotFoundError("model.json: no such file")

    async def run(self, ctx: Context) -> None:  # pragma: no cover - never reached
        raise AssertionError("unreachable")


registry.register("test-badinit", BadInit)
