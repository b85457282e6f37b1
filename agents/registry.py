"""Algorithms by name: how the CLI, the benchmarks and the service build and restore agents.

Each entry points lazily at `module:Class` so that importing the registry stays cheap.
An agent class has a pydantic `Config` model (`agent_cls.config_class`) whose defaults
are the paper's; unknown or out-of-range parameters fail validation with their name.
"""

from __future__ import annotations

import importlib
from typing import Any

from pydantic import BaseModel

from agents.base import Agent

ALGORITHMS: dict[str, str] = {
    "naf": "agents.naf:NAF",
    "naf2": "agents.naf:NAF2",
    "ae-dyna-sac": "agents.ae_dyna:AEDynaSAC",
    "me-trpo": "agents.ae_dyna:METRPO",
}


class UnknownAlgorithm(ValueError):
    pass


def agent_class(name: str) -> type[Agent[Any]]:
    try:
        target = ALGORITHMS[name]
    except KeyError:
        raise UnknownAlgorithm(
            f"unknown algorithm '{name}'; known: {', '.join(sorted(ALGORITHMS)) or 'none'}"
        ) from None
    module, _, cls = target.partition(":")
    result = getattr(importlib.import_module(module), cls)
    if not (isinstance(result, type) and issubclass(result, Agent)):
        raise UnknownAlgorithm(f"'{target}' is not an agents.base.Agent")
    return result


def config_class(name: str) -> type[BaseModel]:
    return agent_class(name).config_class


def make_agent(name: str, params: dict[str, Any] | None = None, seed: int | None = None) -> Agent[Any]:
    """Build an agent; `params` are validated against its config (pydantic ValidationError names the field)."""
    cls = agent_class(name)
    config = cls.config_class.model_validate(params or {})
    return cls(config=config, seed=seed)


def load_agent(name: str, data: bytes) -> Agent[Any]:
    return agent_class(name).load(data)
