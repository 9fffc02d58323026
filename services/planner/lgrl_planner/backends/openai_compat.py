"""One chat-completions client for every OpenAI-compatible server: DeepSeek, OpenAI, vLLM, Ollama,
the llama.cpp server. Presets (presets.py) only fill in its ChatConfig.

Failure policy, per decision:
- an HTTP attempt has its own timeout; the whole decision has a deadline, retries and the re-ask
  included;
- 429, 5xx, timeouts and connection errors are retried with jittered exponential backoff, waiting
  at least what Retry-After asks (seconds or an HTTP date); a wait that would pass the deadline is
  not started;
- other 4xx (400 bad request, 401/403 key, 402 balance, 404 model, 422 parameters) are never
  retried: trying again cannot help;
- an answer that does not parse or does not fit the world is re-asked once (dialogue.converse);
- a 400 whose error text says the prompt is past the model's context is a ContextOverflow, which
  dialogue.converse answers by asking with fewer previous subgoals in the prompt;
- a 400 or 422 to a request that carried `response_format` (structured.py), or a 5xx whose error
  text names the field, is taken for a server that does not take it: the request is sent again at
  once without it, this backend sends none from then on, and the decision's errors (so its trace)
  say so.

The API key is sent in the Authorization header and nowhere else: it is not in the config's repr,
the log lines or the error strings (a server's error text is scrubbed of it too).
"""

from __future__ import annotations

import asyncio
import email.utils
import logging
import random
import re
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import dataclass, field
from datetime import datetime, timezone
from typing import Any

import httpx
from pydantic import SecretStr

from lgrl_shared.schemas import Subgoal, WorldState
from lgrl_shared.subgoal_space import valid_subgoals

from lgrl_planner.backends.base import DEADLINE_MARGIN_S, DECISION_DEADLINE, BackendAnswer
from lgrl_planner.backends.dialogue import CallFailed, CallLog, Completion, ContextOverflow, converse
from lgrl_planner.backends.structured import Dialect, response_format
from lgrl_planner.prompts import PROMPT_VERSION, Message

logger = logging.getLogger(__name__)

RETRY_STATUSES = frozenset({429}) | frozenset(range(500, 600))
# What a server that does not know `response_format` (or this shape of it) answers: 400 from
# most, 422 from FastAPI-based ones, and 500 from llama-cpp-python's server, whose validation error
# of the field escapes as a 500 that names it ("('body', 'response_format', 'type')").
FORMAT_REJECTED_STATUSES = frozenset({400, 422})


# How servers say that the prompt is longer than the model's context: OpenAI, DeepSeek, vLLM and
# llama-cpp-python ("This model's maximum context length is 2048 tokens. However, you requested
# ..."), OpenAI's error code, and llama.cpp's own server ("exceeds the available context size").
_CONTEXT_OVERFLOW = re.compile(r"maximum context length|context_length_exceeded|exceeds the available context size", re.I)
_ERROR_TEXT_CHARS = 200


def refuses_format(status: int, detail: str) -> bool:
    """Whether an error answer to a request with `response_format` is a refusal of that field."""
    return status in FORMAT_REJECTED_STATUSES or (status >= 500 and "response_format" in detail)


def exceeds_context(status: int, detail: str) -> bool:
    """Whether an error answer says the prompt does not fit the model's context."""
    return status == 400 and _CONTEXT_OVERFLOW.search(detail) is not None


@dataclass(frozen=True)
class ChatConfig:
    """Where and how to ask. `backend` is the name answers and traces carry ("deepseek", ...)."""

    backend: str
    base_url: str
    model: str
    api_key: SecretStr | None = field(default=None, repr=False)
    temperature: float = 0.0
    top_p: float = 1.0
    max_tokens: int = 1024
    attempt_timeout_s: float = 20.0
    deadline_s: float = 60.0
    max_retries: int = 2
    backoff_base_s: float = 0.5
    backoff_max_s: float = 8.0
    structured_output: str = "off"  # resolved: json_schema, json_object or off (never auto)
    dialect: Dialect = "openai"
    prompt_version: str = PROMPT_VERSION

    @property
    def url(self) -> str:
        return self.base_url.rstrip("/") + "/chat/completions"


def parse_retry_after(value: str | None, now: datetime | None = None) -> float | None:
    """Seconds to wait from a Retry-After header: delta-seconds or an HTTP date; None if absent or bad."""
    if value is None:
        return None
    text = value.strip()
    try:
        return max(0.0, float(text))
    except ValueError:
        pass
    try:
        when = email.utils.parsedate_to_datetime(text)
    except (TypeError, ValueError):
        return None
    if when.tzinfo is None:
        when = when.replace(tzinfo=timezone.utc)
    return max(0.0, (when - (now or datetime.now(timezone.utc))).total_seconds())


def backoff_delay(attempt: int, retry_after: float | None, config: ChatConfig, rng: random.Random) -> float:
    """Delay before retry number `attempt + 1`: exponential with jitter in [50%, 100%], capped,
    and never shorter than the server's Retry-After."""
    exp = min(config.backoff_max_s, config.backoff_base_s * (2.0**attempt))
    delay = exp * rng.uniform(0.5, 1.0)
    return max(delay, retry_after) if retry_after is not None else delay


class OpenAICompatBackend:
    """Backend over an OpenAI-compatible /chat/completions endpoint, one keep-alive httpx client."""

    def __init__(
        self,
        config: ChatConfig,
        *,
        transport: httpx.AsyncBaseTransport | None = None,
        rng: random.Random | None = None,
        sleep: Callable[[float], Awaitable[None]] = asyncio.sleep,
    ) -> None:
        self.config = config
        self.name = config.backend
        self._rng = rng or random.Random()
        self._sleep = sleep
        self._format_rejected: str | None = None  # the server's words, once it refused response_format
        self._client = httpx.AsyncClient(
            transport=transport,
            timeout=config.attempt_timeout_s,
            limits=httpx.Limits(max_connections=64, max_keepalive_connections=16, keepalive_expiry=30.0),
        )

    def cache_identity(self) -> dict[str, Any]:
        c = self.config
        return {
            "backend": c.backend,
            "base_url": c.base_url.rstrip("/"),
            "model": c.model,
            "temperature": c.temperature,
            "top_p": c.top_p,
            "max_tokens": c.max_tokens,
            "prompt_version": c.prompt_version,
            "structured_output": c.structured_output,
        }

    @property
    def structured_output(self) -> str:
        """The mode requests are sent with now: the configured one until the server refused it."""
        return "off" if self._format_rejected is not None else self.config.structured_output

    async def plan(self, world: WorldState, history: Sequence[Subgoal], description: str) -> BackendAnswer:
        deadline = asyncio.get_running_loop().time() + self.config.deadline_s
        chain_deadline = DECISION_DEADLINE.get()
        if chain_deadline is not None:
            deadline = min(deadline, chain_deadline - DEADLINE_MARGIN_S)

        mode = self.structured_output
        options = [sg.text for sg in valid_subgoals(world)]
        fmt = response_format(mode, self.config.dialect, options, with_reasoning=self.config.prompt_version == PROMPT_VERSION)

        async def complete(messages: list[Message], log: CallLog) -> Completion:
            return await self._complete(messages, log, deadline, fmt)

        return await converse(
            complete, world, history, description, backend=self.name, model=self.config.model,
            version=self.config.prompt_version, options=options, json_answer=mode != "off",
        )

    async def aclose(self) -> None:
        await self._client.aclose()

    # --- one completion, with retries --------------------------------------------------------

    def _redact(self, text: str) -> str:
        key = self.config.api_key.get_secret_value() if self.config.api_key else ""
        return text.replace(key, "***") if key else text

    def _fail(self, message: str, log: CallLog, *, status: int | None = None, retryable: bool = False) -> CallFailed:
        return CallFailed(self.name, self._redact(message), log, status=status, retryable=retryable)

    def _headers(self) -> dict[str, str]:
        headers = {"Accept": "application/json"}
        if self.config.api_key is not None and self.config.api_key.get_secret_value():
            headers["Authorization"] = f"Bearer {self.config.api_key.get_secret_value()}"
        return headers

    def _body(self, messages: list[Message], fmt: dict[str, Any] | None) -> dict[str, Any]:
        c = self.config
        body: dict[str, Any] = {
            "model": c.model,
            "messages": messages,
            "temperature": c.temperature,
            "top_p": c.top_p,
            "max_tokens": c.max_tokens,
            "stream": False,
        }
        if fmt is not None and self._format_rejected is None:
            body["response_format"] = fmt
        return body

    def _remember_refusal(self, status: int, detail: str, log: CallLog) -> None:
        """The server refused `response_format` (the request without it was answered): remember
        it, and say so in the trace and the log."""
        self._format_rejected = detail
        note = (f"structured output {self.config.structured_output} refused by the server (HTTP {status}: {detail}); "
                "asked again without response_format, which this backend no longer sends")
        log.errors.append(note)
        logger.warning("%s (%s): %s", self.name, self.config.model, note)

    async def _complete(self, messages: list[Message], log: CallLog, deadline: float, fmt: dict[str, Any] | None = None) -> Completion:
        loop = asyncio.get_running_loop()
        body = self._body(messages, fmt)
        attempt = 0
        # An error answer that may be a refusal of response_format: the request is sent again
        # without the field, and the refusal is remembered only once that one is answered. A 400
        # for another reason fails again without it, and the field stays for the next decisions.
        suspected: tuple[int, str] | None = None
        while True:
            remaining = deadline - loop.time()
            if remaining <= 0:
                raise self._fail(f"the decision's deadline passed after {attempt} attempt(s)", log, retryable=True)
            timeout = min(self.config.attempt_timeout_s, remaining)
            status: int | None = None
            retry_after: float | None = None
            try:
                response = await self._client.post(self.config.url, json=body, headers=self._headers(), timeout=timeout)
            except httpx.TimeoutException:
                detail = f"no answer within {timeout:.3g}s"
            except httpx.TransportError as exc:
                detail = f"connection error ({type(exc).__name__}: {exc})"
            else:
                status = response.status_code
                if status == 200:
                    if suspected is not None:
                        self._remember_refusal(*suspected, log)
                    return self._completion(response, log)
                # The raised error appends "(HTTP status)" itself; log lines lead with it.
                detail = self._error_text(response)
                if exceeds_context(status, detail):
                    # Not a refusal of response_format: the field stays, and the question is
                    # asked again shorter (dialogue.converse).
                    raise ContextOverflow(self.name, self._redact(detail), log, status=status)
                if "response_format" in body and refuses_format(status, detail):
                    suspected = (status, detail)
                    body.pop("response_format")
                    continue  # at once, and not counted as a retry: the request itself changed
                if suspected is not None:
                    log.errors.append(f"asked again without response_format after HTTP {suspected[0]}: {suspected[1]}; "
                                      "that failed too, so the field was not the cause and is kept")
                    body["response_format"] = fmt  # for this decision's retries too
                    suspected = None
                if status not in RETRY_STATUSES:
                    raise self._fail(detail, log, status=status)
                retry_after = parse_retry_after(response.headers.get("retry-after"))
            problem = f"HTTP {status}: {detail}" if status else detail
            log.errors.append(self._redact(f"attempt {attempt + 1}: {problem}"))
            logger.warning("%s (%s) attempt %d failed: %s", self.name, self.config.model, attempt + 1, self._redact(problem))
            if attempt >= self.config.max_retries:
                raise self._fail(f"gave up after {attempt + 1} attempts; last: {detail}", log, status=status, retryable=True)
            delay = backoff_delay(attempt, retry_after, self.config, self._rng)
            if loop.time() + delay >= deadline:
                raise self._fail(
                    f"{detail}; the next try (in {delay:.3g}s) would pass the decision's deadline",
                    log, status=status, retryable=True,
                )
            await self._sleep(delay)
            attempt += 1
            log.retries += 1

    def _error_text(self, response: httpx.Response) -> str:
        """The server's own error message (OpenAI style {"error": {"message": ...}}), short."""
        try:
            data = response.json()
            err = data.get("error") if isinstance(data, dict) else None
            text = err.get("message") if isinstance(err, dict) else (err if isinstance(err, str) else None)
            text = text or response.text
        except ValueError:
            text = response.text
        text = " ".join(str(text).split())
        return self._redact(text[:_ERROR_TEXT_CHARS] or response.reason_phrase or "no error text")

    def _completion(self, response: httpx.Response, log: CallLog) -> Completion:
        try:
            data = response.json()
            choice = data["choices"][0]
            message = choice["message"]
            content = message.get("content") or ""
            usage = data.get("usage") or {}
            if not isinstance(content, str):
                raise TypeError("message.content is not a string")
            reasoning = message.get("reasoning_content")
            return Completion(
                text=content,
                reasoning=reasoning if isinstance(reasoning, str) and reasoning else None,
                finish_reason=choice.get("finish_reason"),
                prompt_tokens=int(usage.get("prompt_tokens") or 0),
                completion_tokens=int(usage.get("completion_tokens") or 0),
            )
        except (ValueError, KeyError, IndexError, TypeError, AttributeError) as exc:
            raise self._fail(f"the 200 response is not a chat completion ({type(exc).__name__}: {exc})", log) from exc
