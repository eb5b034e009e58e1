"""Resolving a run's configuration: a named preset, then the user's `--set key=value` overrides.

Keys without a prefix belong to the method and must exist in its "default" preset (so a typo fails instead of
being silently ignored); values are coerced to the type of that default. Keys `dataset.<name>` go to the
scene loader and are checked against its keyword arguments the same way.
"""

from __future__ import annotations

import inspect
from typing import Any, Callable

from harness.core.errors import HarnessError, suggest

_TRUE = {"1", "true", "yes", "on"}
_FALSE = {"0", "false", "no", "off"}


def parse_literal(text: str) -> Any:
    """Best-effort typed value from a string: bool, int, float, none, else the string itself."""
    low = text.strip().lower()
    if low in ("true", "false"):
        return low == "true"
    if low in ("none", "null"):
        return None
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    return text


def coerce(key: str, text: str, default: Any) -> Any:
    """Convert `text` to the type of `default`; one-line HarnessError when it does not parse."""
    if not isinstance(text, str):  # programmatic callers pass typed values
        return text
    try:
        if isinstance(default, bool):
            low = text.strip().lower()
            if low in _TRUE:
                return True
            if low in _FALSE:
                return False
            raise ValueError
        if isinstance(default, int):
            return int(text)
        if isinstance(default, float):
            return float(text)
        if isinstance(default, (list, tuple)):
            return type(default)(parse_literal(p) for p in text.split(",") if p.strip())
        if default is None:
            return parse_literal(text)
        return text
    except ValueError:
        raise HarnessError(f"--set {key}={text}: expected {type(default).__name__}") from None


def parse_overrides(pairs: tuple[str, ...] | list[str]) -> dict[str, str]:
    """['a=1', 'dataset.n_views=8'] -> {'a': '1', 'dataset.n_views': '8'}."""
    out: dict[str, str] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key.strip():
            raise HarnessError(f"--set {pair}: expected key=value")
        out[key.strip()] = value
    return out


def split_overrides(overrides: dict[str, str]) -> tuple[dict[str, str], dict[str, str]]:
    """Separate method keys from `dataset.*` keys (prefix removed)."""
    method, dataset = {}, {}
    for key, value in overrides.items():
        if key.startswith("dataset."):
            dataset[key[len("dataset."):]] = value
        else:
            method[key] = value
    return method, dataset


def resolve_method_config(method_name: str, presets: dict[str, dict], preset: str, overrides: dict[str, str]) -> dict:
    """Preset `preset` (on top of "default") with overrides applied and type-checked."""
    if preset not in presets:
        raise HarnessError(f"method '{method_name}' has no preset '{preset}'{suggest(preset, list(presets))}; presets: {', '.join(presets)}")
    defaults = presets.get("default", {})
    config = {**defaults, **presets[preset]}
    for key, text in overrides.items():
        if key not in config:
            raise HarnessError(
                f"method '{method_name}' has no option '{key}'{suggest(key, list(config))}; options: {', '.join(sorted(config))}"
            )
        config[key] = coerce(key, text, config[key])
    return config


def resolve_loader_options(dataset: str, loader: Callable, fixed: dict, overrides: dict[str, str]) -> dict:
    """Loader keyword options: the registry's fixed ones plus `dataset.*` overrides, checked against the signature."""
    params = {
        name: p.default
        for name, p in inspect.signature(loader).parameters.items()
        if p.kind in (p.KEYWORD_ONLY, p.POSITIONAL_OR_KEYWORD) and p.default is not inspect.Parameter.empty
    }
    options = dict(fixed)
    for key, text in overrides.items():
        if key not in params or key in fixed:
            choices = [k for k in params if k not in fixed]
            raise HarnessError(
                f"dataset '{dataset}' has no option '{key}'{suggest(key, choices)}; options: {', '.join(choices) or 'none'}"
            )
        options[key] = coerce(f"dataset.{key}", text, params[key])
    return options
