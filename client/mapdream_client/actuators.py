"""Actuators: what executes an action chunk on the robot.

The control loop hands an actuator each chunk already cut under the execution policy (the
actions in order, up to and including the first STOP; an empty chunk is STOP), waits for
`execute` to return, and only then asks the server again. Implementations: `PrintActuator`
(log each action), `mapdream_client.sim.SimulatorActuator` (steps our simulator), and user
code loaded with `load_actuator("package.module:function")`, a function called with the
chunk's action names (`STOP`, `MOVE_FORWARD`, `TURN_LEFT`, `TURN_RIGHT`).
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Callable, Sequence
from typing import Protocol, TextIO

from mapdream_client.results import ACTION_NAMES


class Actuator(Protocol):
    """Executes one chunk of actions, in order, before returning."""

    def execute(self, actions: Sequence[str]) -> None:
        """Run `actions` (names from `ACTION_NAMES`) in order."""
        ...


class PrintActuator:
    """Writes each chunk as one line (`step 3: MOVE_FORWARD TURN_LEFT`); moves nothing."""

    def __init__(self, stream: TextIO | None = None) -> None:
        self.stream = stream
        self.chunks = 0

    def execute(self, actions: Sequence[str]) -> None:
        """Print the chunk."""
        print(f"step {self.chunks}: {' '.join(actions)}", file=self.stream or sys.stdout)
        self.chunks += 1


class CallableActuator:
    """User code: a function `f(actions: list[str]) -> None` as an `Actuator`."""

    def __init__(self, function: Callable[[list[str]], object], name: str = "") -> None:
        self.function = function
        self.name = name or getattr(function, "__qualname__", repr(function))

    def execute(self, actions: Sequence[str]) -> None:
        """Call the function with the chunk's names."""
        self.function(list(actions))


def load_actuator(spec: str) -> Actuator:
    """`module:attribute` -> an actuator.

    The attribute may be a function taking the action names, an object with `execute`,
    or a class (or factory) called with no arguments that returns either.

    Raises:
        ValueError: `spec` is not `module:attribute`, the module or attribute is missing,
            or the attribute is not callable.
    """
    module_name, sep, attr = spec.partition(":")
    if not sep or not module_name or not attr:
        raise ValueError(f"--actuator {spec!r}: expected MODULE:FUNCTION (e.g. my_robot:drive)")
    try:
        module = importlib.import_module(module_name)
    except ImportError as err:
        raise ValueError(f"--actuator {spec!r}: cannot import {module_name!r} ({err})") from None
    target = module
    for part in attr.split("."):
        if not hasattr(target, part):
            raise ValueError(f"--actuator {spec!r}: {module_name!r} has no {attr!r}")
        target = getattr(target, part)
    if isinstance(target, type):
        target = target()
    if hasattr(target, "execute"):
        return target  # type: ignore[return-value]
    if not callable(target):
        raise ValueError(f"--actuator {spec!r}: {attr!r} is not callable")
    return CallableActuator(target, spec)


def cut_chunk(action_ids: Sequence[int]) -> list[str]:
    """The execution policy: the actions in order up to the first STOP; empty is STOP."""
    names: list[str] = []
    for a in action_ids or (0,):
        names.append(ACTION_NAMES[a])
        if a == 0:
            break
    return names
