"""'Did you mean' for names a user types (machines, agent params): one message, the same in the CLI and the API.

Lives at the bottom layer (no imports from agents or service) so that the machines file, the agents'
configs and the API can all use it.
"""

from __future__ import annotations

import difflib
from collections.abc import Iterable
from typing import Any


def did_you_mean(word: str, choices: Iterable[str]) -> str | None:
    """The closest of `choices` to a mistyped `word`, or None when none is close."""
    matches = difflib.get_close_matches(word, list(choices), n=1, cutoff=0.6)
    return matches[0] if matches else None


def unknown_name(what: str, word: str, choices: Iterable[str]) -> str:
    """The message "unknown machine 'fermi-sm'; did you mean 'fermi-sim'? known: a, b" (the hint only when close)."""
    known = sorted(choices)
    guess = did_you_mean(word, known)
    hint = f"; did you mean '{guess}'?" if guess else ";"
    return f"unknown {what} '{word}'{hint} known: {', '.join(known) or 'none'}"


def config_error(model: Any, errors: list[Any]) -> tuple[tuple[str | int, ...], str]:
    """The first of a pydantic `ValidationError.errors()` of config `model`, as (loc, message).

    An unknown field (pydantic's "Extra inputs are not permitted") names the valid fields and the
    closest one, which is what a user who typed `gama=0.9` needs to see."""
    first = errors[0]
    loc = tuple(first["loc"])
    if first.get("type") == "extra_forbidden" and len(loc) == 1:
        return loc, unknown_name("parameter", str(loc[0]), model.model_fields)
    return loc, str(first["msg"])
