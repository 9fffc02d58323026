"""Named presets of the OpenAI-compatible client: which server, which model, which key.

- `deepseek`: https://api.deepseek.com, model deepseek-chat or deepseek-reasoner
  (settings.deepseek_model), key DEEPSEEK_API_KEY;
- `openai`: https://api.openai.com/v1, gpt-4o, key OPENAI_API_KEY;
- `openai-compatible`: any base URL (vLLM, Ollama, llama.cpp server), key optional;
- `local`: the llama.cpp server of `lgrl-planner llm-serve` (llama-cpp-python, a small GGUF model
  shipped by a package), settings.local_base_url, no key, the compact prompt by default.

Each preset also says which structured output `auto` means for its server and how that server
spells a JSON schema (backends/structured.py).

Keys come from the Settings object (SecretStr), never from os.environ here.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from pydantic import SecretStr

from lgrl_planner.backends.openai_compat import ChatConfig
from lgrl_planner.backends.structured import Dialect, resolve_mode
from lgrl_planner.prompts import COMPACT_PROMPT_VERSION, PROMPT_VERSION
from lgrl_planner.settings import Settings


@dataclass(frozen=True)
class Preset:
    name: str
    base_url: Callable[[Settings], str]
    model: Callable[[Settings], str]
    api_key: Callable[[Settings], SecretStr | None]
    key_env: str  # where the key comes from, for the error that says it is missing
    key_required: bool
    auto_structured: str = "json_schema"  # what `structured_output=auto` sends this server
    dialect: Dialect = "openai"
    default_prompt: str = PROMPT_VERSION


PRESETS: dict[str, Preset] = {
    "deepseek": Preset(
        name="deepseek",
        base_url=lambda s: s.deepseek_base_url,
        model=lambda s: s.deepseek_model,
        api_key=lambda s: s.deepseek_api_key,
        key_env="DEEPSEEK_API_KEY",
        key_required=True,
        auto_structured="json_object",  # DeepSeek has JSON mode, no schemas
    ),
    "openai": Preset(
        name="openai",
        base_url=lambda s: s.openai_base_url,
        model=lambda s: s.openai_model,
        api_key=lambda s: s.openai_api_key,
        key_env="OPENAI_API_KEY",
        key_required=True,
    ),
    "openai-compatible": Preset(
        name="openai-compatible",
        base_url=lambda s: s.compat_base_url,
        model=lambda s: s.compat_model,
        api_key=lambda s: s.compat_api_key,
        key_env="LGRL_PLANNER_API_KEY",
        key_required=False,
    ),
    "local": Preset(
        name="local",
        base_url=lambda s: s.local_base_url,
        model=lambda s: s.local_model,
        api_key=lambda s: None,
        key_env="",
        key_required=False,
        dialect="llama.cpp",
        default_prompt=COMPACT_PROMPT_VERSION,
    ),
}


def chat_config(name: str, settings: Settings) -> ChatConfig:
    """The ChatConfig of preset `name`; ValueError if it is unknown or its key is required and unset."""
    preset = PRESETS.get(name)
    if preset is None:
        raise ValueError(f"unknown LLM preset {name!r}; presets: {', '.join(PRESETS)}")
    key = preset.api_key(settings)
    if preset.key_required and (key is None or not key.get_secret_value()):
        raise ValueError(f"backend {name!r} needs an API key: set {preset.key_env} in the planner's environment")
    return ChatConfig(
        backend=name,
        base_url=preset.base_url(settings),
        model=preset.model(settings),
        api_key=key,
        temperature=settings.temperature,
        top_p=settings.top_p,
        max_tokens=settings.max_tokens,
        attempt_timeout_s=settings.attempt_timeout_s,
        deadline_s=settings.total_deadline_s,
        max_retries=settings.max_retries,
        backoff_base_s=settings.backoff_base_s,
        backoff_max_s=settings.backoff_max_s,
        structured_output=resolve_mode(settings.structured_output, preset.auto_structured),
        dialect=preset.dialect,
        prompt_version=settings.prompt_version or preset.default_prompt,
    )
