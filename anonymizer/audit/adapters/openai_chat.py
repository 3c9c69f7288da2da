"""Adapters for any OpenAI-compatible chat-completions API (vLLM, Ollama, LM Studio, hosted).

The ``openai`` client talks to ``base_url`` (for example ``http://127.0.0.1:8000/v1`` where vLLM
serves Qwen2.5-VL) with the key read from the environment variable ``api_key_env``. Frames are
sent as ``image_url`` parts holding ``data:image/jpeg;base64`` URLs. The client's own retries are
off: :mod:`anonymizer.audit.adapters.calls` retries, so every attempt is counted and backed off.
"""

from __future__ import annotations

import base64
import json
import logging
import os
from typing import Sequence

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

_LOCAL_KEY = "not-needed"  # local servers (vLLM, Ollama) accept any key; the client insists on one


class _OpenAIChat:
    name = "openai-chat"
    default_model = "Qwen/Qwen2.5-VL-7B-Instruct"

    def __init__(self, config):
        self.config = config
        self.model = config.model or self.default_model
        if not config.base_url:
            raise AdapterError(self.name, "base_url is required (e.g. http://127.0.0.1:8000/v1)")
        require_local_or_allowed(self.name, config.base_url, config.allow_remote)
        key = os.environ.get(config.api_key_env) if config.api_key_env else None
        if not key and not is_loopback(config.base_url):
            raise AdapterError(self.name, f"no API key: set ${config.api_key_env or 'OPENAI_API_KEY'} (api_key_env)")
        import openai

        self._openai = openai
        self._client = openai.OpenAI(
            base_url=config.base_url,
            api_key=key or _LOCAL_KEY,
            timeout=config.timeout_s,
            max_retries=0,
            http_client=capped_client(self.name, config.timeout_s, config.max_answer_bytes),
        )

    def _complete(self, messages: list[dict]) -> str:
        openai = self._openai
        extra = {"temperature": self.config.temperature} if self.config.temperature is not None else {}
        try:
            response = self._client.chat.completions.create(
                model=self.model, messages=messages, max_tokens=self.config.max_tokens, **extra
            )
        except openai.APITimeoutError as exc:
            raise TransientAdapterError(self.name, f"timed out after {self.config.timeout_s:g} s") from exc
        except openai.APIConnectionError as exc:
            raise TransientAdapterError(self.name, f"cannot connect ({type(exc).__name__})") from exc
        except openai.RateLimitError as exc:
            raise TransientAdapterError(self.name, "rate limited (HTTP 429)") from exc
        except openai.APIStatusError as exc:
            if exc.status_code >= 500:
                raise TransientAdapterError(self.name, f"server error (HTTP {exc.status_code})") from exc
            raise AdapterError(self.name, f"request refused (HTTP {exc.status_code})") from exc
        except openai.OpenAIError as exc:
            raise AdapterError(self.name, f"{type(exc).__name__}: {exc}") from exc
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            # A cut-off or garbled body; a server that does this once may answer well the next time.
            raise TransientAdapterError(self.name, f"the answer is not valid JSON ({type(exc).__name__})") from exc
        return check_answer_size(self.name, _message_text(self.name, response), self.config.max_answer_bytes)


def _message_text(adapter: str, response) -> str:
    """The first choice's text. The client builds its response objects without validating them,
    so a server's JSON of the wrong shape surfaces here, as any type in any field."""
    choices = getattr(response, "choices", None)
    message = getattr(choices[0], "message", None) if isinstance(choices, list) and choices else None
    content = getattr(message, "content", None)
    if not isinstance(content, str) or not content:
        raise AdapterError(adapter, "the response holds no message")
    return content


class OpenAIChatDescriber(_OpenAIChat):
    """A vision-language chat model describes sampled frames."""

    def describe(self, frames: Sequence[JpegFrame], prompt: str) -> str:
        content: list[dict] = [{"type": "text", "text": prompt}]
        for frame in frames:
            url = "data:image/jpeg;base64," + base64.b64encode(frame).decode("ascii")
            content.append({"type": "image_url", "image_url": {"url": url}})
        return self._complete([{"role": "user", "content": content}]).strip()


class OpenAIChatJudge(_OpenAIChat):
    """A chat model compares two descriptions and answers with a percentage."""

    default_model = "Qwen/Qwen2.5-7B-Instruct"

    def judge(self, first: str, second: str, prompt: str) -> Judgement:
        messages = [
            {"role": "system", "content": f"{prompt}\n\n{JUDGE_ANSWER_FORMAT}"},
            {"role": "user", "content": judge_request(first, second)},
        ]
        return parse_judgement(self.name, self._complete(messages))
