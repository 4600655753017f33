"""Long work as generators, so Blender's modal operators can show progress and cancel.

A step is a generator that yields ``Progress`` between chunks of work and
returns its result. ``yield from`` composes steps; ``run`` drives one to the end
(scripts, tests, ``blender -b``). Closing the generator cancels it: nothing the
core does touches Blender data, so a cancel leaves the scene as it was.
"""

from collections.abc import Callable, Generator
from dataclasses import dataclass
from typing import TypeVar

T = TypeVar("T")


@dataclass(frozen=True)
class Progress:
    fraction: float  # 0..1 of the whole job
    message: str


Step = Generator[Progress, None, T]


def run(step: "Step[T]", report: Callable[[Progress], None] | None = None) -> T:
    """Drive a step to completion, passing each Progress to ``report``."""
    while True:
        try:
            p = next(step)
        except StopIteration as stop:
            return stop.value
        if report is not None:
            report(p)


def at_once(work: Callable[..., T], *args, **kwargs) -> "Step[T]":
    """Quick work as a step: it reports nothing, and gives ``work(*args, **kwargs)``."""
    yield from ()
    return work(*args, **kwargs)


def scaled(step: "Step[T]", start: float, stop: float) -> "Step[T]":
    """Map a sub-step's 0..1 progress into [start, stop] of its parent."""
    span = stop - start
    while True:
        try:
            p = next(step)
        except StopIteration as done:
            return done.value
        yield Progress(start + span * min(max(p.fraction, 0.0), 1.0), p.message)
