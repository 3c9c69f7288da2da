"""Adapters by name, from the entry-point groups ``anonymizer.describers`` and ``anonymizer.judges``.

A lab adds its own adapter by declaring, in its package's metadata::

    [project.entry-points."anonymizer.describers"]
    my-vlm = "my_lab.audit:MyDescriber"

The object named is called with the :class:`~anonymizer.audit.config.AdapterConfig` and must
return a :class:`~anonymizer.audit.adapters.base.Describer` (or ``Judge``). The adapters this
package ships are also listed here, so they resolve even where its own entry points are not
installed (a source checkout); an installed entry point of the same name takes precedence.
"""

from __future__ import annotations

import importlib
import logging
from importlib.metadata import entry_points
from typing import Callable

from anonymizer.audit.adapters.base import AdapterError, Describer, Judge
from anonymizer.core.errors import ConfigError

logger = logging.getLogger(__name__)

DESCRIBER_GROUP = "anonymizer.describers"
JUDGE_GROUP = "anonymizer.judges"

BUILTIN_DESCRIBERS: dict[str, str] = {
    "fake-motion": "anonymizer.audit.adapters.fake:MotionDescriber",
    "openai-chat": "anonymizer.audit.adapters.openai_chat:OpenAIChatDescriber",
    "gemini": "anonymizer.audit.adapters.gemini:GeminiDescriber",
}
BUILTIN_JUDGES: dict[str, str] = {
    "fake-overlap": "anonymizer.audit.adapters.fake:OverlapJudge",
    "embedding-minilm": "anonymizer.audit.adapters.embedding:EmbeddingJudge",
    "openai-chat": "anonymizer.audit.adapters.openai_chat:OpenAIChatJudge",
    "gemini": "anonymizer.audit.adapters.gemini:GeminiJudge",
}


def _load_target(target: str) -> Callable:
    module, _, attr = target.partition(":")
    obj = importlib.import_module(module)
    for part in attr.split("."):
        obj = getattr(obj, part)
    return obj


def available(group: str) -> dict[str, str]:
    """Adapter name -> ``module:object`` for a group, built-ins first, entry points over them."""
    found = dict(BUILTIN_DESCRIBERS if group == DESCRIBER_GROUP else BUILTIN_JUDGES if group == JUDGE_GROUP else {})
    for ep in entry_points(group=group):
        found[ep.name] = ep.value
    return found


def _factory(group: str, name: str) -> Callable:
    for ep in entry_points(group=group):
        if ep.name == name:
            return ep.load()
    builtins = BUILTIN_DESCRIBERS if group == DESCRIBER_GROUP else BUILTIN_JUDGES
    if name in builtins:
        return _load_target(builtins[name])
    raise ConfigError(f"no adapter {name!r} in {group}; available: {', '.join(sorted(available(group)))}")


def load_describer(config) -> Describer:
    """The describer ``config.adapter`` names, built from ``config``."""
    describer = _factory(DESCRIBER_GROUP, config.adapter)(config)
    if not isinstance(describer, Describer):
        raise AdapterError(config.adapter, "does not implement the Describer interface (name, model, describe)")
    return describer


def load_judge(config) -> Judge:
    """The judge ``config.adapter`` names, built from ``config``."""
    judge = _factory(JUDGE_GROUP, config.adapter)(config)
    if not isinstance(judge, Judge):
        raise AdapterError(config.adapter, "does not implement the Judge interface (name, model, judge)")
    return judge
