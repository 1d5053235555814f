"""std_msgs/String <-> instruction text."""

from __future__ import annotations

from typing import Any

from msg_adapters.errors import InstructionError
from msg_adapters.flavour import Flavour, make

DEFAULT_MAX_LENGTH = 512


def string_to_instruction(msg: Any, *, max_length: int = DEFAULT_MAX_LENGTH) -> str:
    """The instruction in a ``std_msgs/String``, whitespace-stripped; empty or over-long is an error."""
    return check_instruction(str(msg.data), max_length=max_length)


def check_instruction(text: str, *, max_length: int = DEFAULT_MAX_LENGTH) -> str:
    """``text`` stripped, after checking it is non-empty and at most ``max_length`` characters."""
    stripped = text.strip()
    if not stripped:
        raise InstructionError("instruction is empty; expected a task description such as "
                               "'transfer the cube to the left arm'")
    if len(stripped) > max_length:
        raise InstructionError(
            f"instruction has {len(stripped)} characters; expected at most {max_length} "
            f"(starts with {stripped[:40]!r})"
        )
    return stripped


def instruction_to_string(text: str, *, max_length: int = DEFAULT_MAX_LENGTH,
                          flavour: Flavour = "rclpy") -> Any:
    """A ``std_msgs/String`` carrying the checked instruction."""
    return make("std_msgs/msg/String", flavour,
                data=check_instruction(text, max_length=max_length))
