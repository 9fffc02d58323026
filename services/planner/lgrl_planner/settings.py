"""The planner's one configuration object, validated once at start-up.

Sources, highest priority first: command-line flags (passed as keyword arguments), `LGRL_PLANNER_*`
environment variables, defaults. API keys come only from the environment (DEEPSEEK_API_KEY,
OPENAI_API_KEY, LGRL_PLANNER_API_KEY) and are SecretStr, so they never show in a repr, a log
line or an error body. Nothing else in the planner reads os.environ.

The defaults need no key and no network: the rule-based backend, data under ./data/planner.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path
import json
from typing import Annotated, Any, Literal
from urllib.parse import urlsplit

from pydantic import AliasChoices, Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from lgrl_planner.backends.rule import RuleOptions

BACKEND_NAMES: tuple[str, ...] = ("rule", "deepseek", "openai", "openai-compatible", "local", "noisy-rule")
NO_FALLBACK = "none"
"""`fallbacks=none`: no fallback at all, not even the rule backend (measuring a model alone)."""

ENV_PREFIX = "LGRL_PLANNER_"


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix=ENV_PREFIX, extra="ignore", frozen=True, validate_default=True)

    # --- server -----------------------------------------------------------------------------
    host: str = Field(default="127.0.0.1", description="interface to listen on")
    port: int = Field(default=8000, ge=0, le=65535, description="TCP port (0: any free port)")
    workers: int = Field(default=1, ge=1, le=64, description="uvicorn worker processes")
    data_dir: Path = Field(default=Path("data/planner"), description="cache and trace store live here")
    log_level: str = Field(default="INFO", description="logging level of the service")

    # --- backends (read by lgrl_planner.backends.chain.build_chain) ---------------------------
    backend: str = Field(default="rule", description=f"first backend of the chain: one of {', '.join(BACKEND_NAMES)}")
    fallbacks: Annotated[list[str], NoDecode] = Field(
        default_factory=lambda: ["rule"],
        description="backends tried, in order, after `backend` fails; rule is the last resort",
    )
    attempt_timeout_s: float = Field(default=20.0, gt=0, description="timeout of one HTTP attempt to an LLM")
    total_deadline_s: float = Field(default=60.0, gt=0, description="deadline of one decision, all retries and fallbacks included")
    max_retries: int = Field(default=2, ge=0, le=10, description="retries per backend on 429, 5xx and timeouts")
    backoff_base_s: float = Field(default=0.5, ge=0, description="first retry delay; doubles, with jitter")
    backoff_max_s: float = Field(default=8.0, ge=0, description="cap of one retry delay (Retry-After is honoured up to the deadline)")
    temperature: float = Field(default=0.0, ge=0, le=2, description="LLM sampling temperature")
    top_p: float = Field(default=1.0, gt=0, le=1, description="LLM nucleus sampling mass")
    max_tokens: int = Field(default=1024, ge=16, le=32768, description="completion token cap per LLM call")

    deepseek_base_url: str = Field(default="https://api.deepseek.com/v1")
    deepseek_model: str = Field(default="deepseek-chat", description="deepseek-chat or deepseek-reasoner")
    deepseek_api_key: SecretStr | None = Field(default=None, validation_alias=AliasChoices("DEEPSEEK_API_KEY"))

    openai_base_url: str = Field(default="https://api.openai.com/v1")
    openai_model: str = Field(default="gpt-4o")
    openai_api_key: SecretStr | None = Field(default=None, validation_alias=AliasChoices("OPENAI_API_KEY"))

    compat_base_url: str = Field(default="http://127.0.0.1:8080/v1", description="any OpenAI-compatible server: vLLM, Ollama, llama.cpp")
    compat_model: str = Field(default="local-model")
    compat_api_key: SecretStr | None = Field(default=None, validation_alias=AliasChoices("LGRL_PLANNER_API_KEY"))

    # --- LLM answers: structured output, prompt, the local llama.cpp server -------------------
    structured_output: str = Field(
        default="auto",
        description="response_format sent to LLMs: auto (what the server takes), json_schema (an enum of the "
                    "subgoals valid in this world), json_object (JSON mode), off",
    )
    prompt_version: str | None = Field(
        default=None, description="prompt template version; unset: the backend's own default (compact for local)"
    )
    local_base_url: str = Field(default="http://127.0.0.1:8081/v1", description="`lgrl-planner llm-serve`'s server")
    local_model: str = Field(default="smollm2-135m-instruct", description="model alias the local server serves")

    rule_door_subgoals: Literal["goal", "all"] = Field(
        default="goal",
        description="the rule planner's closed doors on the way as subgoals of their own: on missions to a goal "
                    "square only (every committed paper-protocol result), or on all (KeyCorridor's key room door)",
    )
    rule_approach_subgoals: bool = Field(
        default=False, description="the rule planner's \"go to X\" before each \"pick up X\" the agent does not face"
    )
    noisy_error_rate: float = Field(default=0.2, ge=0, le=1, description="noisy-rule: share of answers given an LLM-like error (simulation)")
    noisy_seed: int = Field(default=0, description="noisy-rule: seed of its error draws")

    # --- cache ------------------------------------------------------------------------------
    cache_ttl_s: float | None = Field(default=7 * 24 * 3600.0, gt=0, description="lifetime of a cached answer; None: no expiry")
    cache_size_limit_bytes: int = Field(default=1 << 30, ge=1 << 20, description="diskcache size cap; oldest entries are evicted")
    cache_memory_entries: int = Field(
        default=20_000, ge=0, description="answers each process also keeps in memory, in front of diskcache (0: none)"
    )
    singleflight_lease_s: float = Field(default=30.0, gt=0, description="how long a cross-process in-flight lease lives if its holder dies")
    singleflight_poll_s: float = Field(default=0.01, gt=0, description="how often a waiter polls for another process's answer")
    store_retry_s: float = Field(
        default=5.0, gt=0, description="how often a cache that could not be opened (read-only or full data dir) is tried again"
    )

    # --- trace store ------------------------------------------------------------------------
    trace_queue_max_records: int = Field(
        default=5_000, ge=1,
        description="traces queued for the writer beyond which answers wait for their commit (bounds memory under overload)",
    )
    trace_max_rows: int | None = Field(default=1_000_000, ge=1, description="keep at most this many decisions; None: no cap")
    trace_max_age_s: float | None = Field(default=30 * 24 * 3600.0, gt=0, description="drop decisions older than this; None: keep")
    trace_retention_interval_s: float = Field(default=60.0, gt=0, description="how often retention runs")

    # --- shared stores (several planner replicas on one Redis and one Postgres) ----------------
    # Unset, the embedded defaults: diskcache and SQLite under data_dir. SecretStr: a URL may hold a
    # password, and these never show in a log line, a trace or /readyz (stores.redact_url).
    cache_url: SecretStr | None = Field(default=None, description="redis://[:PASS@]HOST:PORT/DB: the answer cache in Redis")
    trace_url: SecretStr | None = Field(default=None, description="postgresql://USER:PASS@HOST:PORT/DB: the traces in Postgres")
    store_timeout_s: float = Field(default=1.0, gt=0, description="one operation on Redis or Postgres; past it the store counts as down")
    cache_max_entries: int = Field(default=1_000_000, ge=1, description="Redis: answers kept; the oldest stored are evicted first")
    trace_backlog_max_records: int = Field(
        default=100_000, ge=0, description="traces held in memory while Postgres is down, written when it is back; past it counted lost"
    )

    # --- security and limits ----------------------------------------------------------------
    auth_tokens: Annotated[list[SecretStr], NoDecode] = Field(
        default_factory=list,
        description="bearer tokens; when any is set, every route but /healthz and /readyz needs one",
    )
    max_body_bytes: int = Field(default=1 << 20, ge=1024, description="larger request bodies get 413")
    max_batch: int = Field(default=1024, ge=1, le=1024, description="most requests in one /v1/plan/batch")

    @field_validator("backend")
    @classmethod
    def _known_backend(cls, name: str) -> str:
        if name not in BACKEND_NAMES:
            raise ValueError(f"unknown backend {name!r}; choose one of {', '.join(BACKEND_NAMES)}")
        return name

    @field_validator("structured_output")
    @classmethod
    def _known_structured_mode(cls, mode: str) -> str:
        modes = ("auto", "json_schema", "json_object", "off")
        if mode not in modes:
            raise ValueError(f"unknown structured output mode {mode!r}; choose one of {', '.join(modes)}")
        return mode

    @field_validator("prompt_version")
    @classmethod
    def _known_prompt(cls, version: str | None) -> str | None:
        from lgrl_planner.prompts import check_prompt_version  # prompts imports no settings

        return None if version is None else check_prompt_version(version)

    @field_validator("fallbacks", "auth_tokens", mode="before")
    @classmethod
    def _split_list(cls, value: Any) -> Any:
        # Lists arrive as "a,b" (a flag or a plain env var) or as a JSON list.
        if isinstance(value, str):
            text = value.strip()
            if text.startswith("["):
                return json.loads(text)
            return [t.strip() for t in text.split(",") if t.strip()]
        return value

    @field_validator("fallbacks")
    @classmethod
    def _known_fallbacks(cls, names: list[str]) -> list[str]:
        if NO_FALLBACK in names and names != [NO_FALLBACK]:
            raise ValueError(f"fallbacks {NO_FALLBACK!r} stands alone: it means no fallback at all")
        unknown = [n for n in names if n not in (*BACKEND_NAMES, NO_FALLBACK)]
        if unknown:
            raise ValueError(f"unknown fallback backends {unknown}; choose from {', '.join(BACKEND_NAMES)}")
        return names

    def rule_options(self) -> RuleOptions:
        """The rule planner's options (rule, noisy-rule, and the rule fallback of every chain)."""
        return RuleOptions(door_subgoals=self.rule_door_subgoals, approach=self.rule_approach_subgoals)

    @property
    def cache_dir(self) -> Path:
        return self.data_dir / "cache"

    @property
    def trace_db(self) -> Path:
        return self.data_dir / "traces.sqlite3"

    def secret_values(self) -> list[str]:
        """Every secret these settings hold (tokens, API keys): what logs and traces must mask."""
        keys = (self.deepseek_api_key, self.openai_api_key, self.compat_api_key)
        found = [s.get_secret_value() for s in (*self.auth_tokens, *keys) if s is not None and s.get_secret_value()]
        # A store URL's password, and the URL itself (a log line may quote either).
        for url in (self.cache_url, self.trace_url):
            if url is not None and (password := urlsplit(url.get_secret_value()).password):
                found += [password, url.get_secret_value()]
        return found

    def public_dict(self) -> dict[str, Any]:
        """Settings safe to log: secrets masked, tokens counted."""
        out = self.model_dump(mode="json", exclude={"auth_tokens"})
        out["auth_tokens"] = f"{len(self.auth_tokens)} set"
        for name in ("cache_url", "trace_url"):
            url = getattr(self, name)
            out[name] = None if url is None else redact_url(url.get_secret_value())
        return out


def redact_url(url: str) -> str:
    """A store URL fit for a log line or /readyz: its password (and a Redis URL's lone password) masked."""
    parts = urlsplit(url)
    if parts.password is None:
        return url
    user = f"{parts.username}:" if parts.username else ":"
    host = parts.hostname or ""
    netloc = f"{user}***@{host}" + (f":{parts.port}" if parts.port else "")
    return parts._replace(netloc=netloc).geturl()


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    """The process-wide settings from the environment (used by uvicorn worker processes)."""
    return Settings()
