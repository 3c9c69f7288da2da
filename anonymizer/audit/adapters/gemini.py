"""Adapters for Google Gemini through the ``google-genai`` client.

Frames go as inline JPEG parts. The key comes from the environment variable ``api_key_env``
(default ``GEMINI_API_KEY``). Gemini is a hosted API, so these adapters refuse to run unless
``allow_remote`` is set, except against a ``base_url`` on this machine (a test server or a
local proxy). The client's own retries are off; :mod:`anonymizer.audit.adapters.calls` retries.
"""

from __future__ import annotations

import json
import logging
import os
from typing import Sequence

import pydantic

from anonymizer.audit.adapters.base import (
    JUDGE_ANSWER_FORMAT,
    AdapterError,
    JpegFrame,
    Judgement,
    TransientAdapterError,
    check_answer_size,
    is_loopback,
    judge_request,
    parse_judgement,
    require_local_or_allowed,
)
from anonymizer.audit.adapters.http import capped_client

logger = logging.getLogger(__name__)


def _transport_errors() -> tuple[type[BaseException], ...]:
    found: list[type[BaseException]] = []
    for module in ("httpx2", "httpx"):
        try:
            lib = __import__(module)
        except ImportError:
            continue
        found.extend([lib.TimeoutException, lib.TransportError])
    return tuple(found)


class _Gemini:
    name = "gemini"
    default_model = "gemini-2.5-flash"

    def __init__(self, config):
        self.config = config
        self.model = config.model or self.default_model
        require_local_or_allowed(self.name, config.base_url, config.allow_remote)
        env = config.api_key_env or "GEMINI_API_KEY"
        key = os.environ.get(env)
        if not key:
            if not is_loopback(config.base_url):
                raise AdapterError(self.name, f"no API key: set ${env} (api_key_env)")
            key = "not-needed"
        from google import genai
        from google.genai import errors, types

        self._errors = errors
        self._types = types
        http_options = types.HttpOptions(
            base_url=config.base_url,
            timeout=int(config.timeout_s * 1000),  # milliseconds
            retry_options=types.HttpRetryOptions(attempts=1),
            httpx_client=capped_client(self.name, config.timeout_s, config.max_answer_bytes),
        )
        self._client = genai.Client(api_key=key, http_options=http_options)
        self._transport = _transport_errors()

    def _generate(self, contents, system: str | None = None) -> str:
        types = self._types
        config = types.GenerateContentConfig(
            system_instruction=system,
            max_output_tokens=self.config.max_tokens,
            temperature=self.config.temperature,
        )
        try:
            response = self._client.models.generate_content(model=self.model, contents=contents, config=config)
        except self._errors.APIError as exc:
            if exc.code in (408, 429) or (exc.code or 0) >= 500:
                raise TransientAdapterError(self.name, f"HTTP {exc.code}") from exc
            raise AdapterError(self.name, f"request refused (HTTP {exc.code})") from exc
        except self._transport as exc:
            raise TransientAdapterError(self.name, f"transport failure ({type(exc).__name__})") from exc
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            # A cut-off or garbled body; a server that does this once may answer well the next time.
            raise TransientAdapterError(self.name, f"the answer is not valid JSON ({type(exc).__name__})") from exc
        except pydantic.ValidationError as exc:
            raise AdapterError(self.name, f"the answer does not have the shape of a response ({exc.error_count()} problem(s))") from exc
        text = response.text
        if not isinstance(text, str) or not text:
            raise AdapterError(self.name, "the response holds no text")
        return check_answer_size(self.name, text, self.config.max_answer_bytes)


class GeminiDescriber(_Gemini):
    """Gemini describes sampled frames."""

    def describe(self, frames: Sequence[JpegFrame], prompt: str) -> str:
        parts = [self._types.Part.from_text(text=prompt)]
        parts += [self._types.Part.from_bytes(data=frame, mime_type="image/jpeg") for frame in frames]
        return self._generate([self._types.Content(role="user", parts=parts)]).strip()


class GeminiJudge(_Gemini):
    """Gemini compares two descriptions and answers with a percentage."""

    def judge(self, first: str, second: str, prompt: str) -> Judgement:
        return parse_judgement(self.name, self._generate(judge_request(first, second), system=f"{prompt}\n\n{JUDGE_ANSWER_FORMAT}"))
