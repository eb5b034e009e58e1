"""Command-line configuration: `--set key=value` pairs split by owner, and loader options checked against signatures.

Keys without a prefix belong to the method (checked and typed by its Options dataclass, harness.core.options);
`dataset.<key>` goes to the scene loader (checked against its keyword arguments, typed like their defaults);
`init.<key>` to the first stage of a two-step run (`init.preset=<name>` picks its preset).
"""

from __future__ import annotations

import inspect
from typing import Any, Callable

from harness.core.errors import HarnessError, suggest
from harness.core.options import coerce_like


def parse_overrides(pairs: tuple[str, ...] | list[str]) -> dict[str, str]:
    """['a=1', 'dataset.n_views=8'] -> {'a': '1', 'dataset.n_views': '8'}; a key given twice is refused."""
    out: dict[str, str] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        key = key.strip()
        if not sep or not key:
            raise HarnessError(f"--set {pair}: expected key=value")
        if key in out and out[key] != value:
            raise HarnessError(f"--set {key} given twice ({out[key]!r} and {value!r})")
        out[key] = value
    return out


def split_overrides(overrides: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any], dict[str, Any]]:
    """(method keys, `dataset.*` keys, `init.*` keys), prefixes removed."""
    method, dataset, init = {}, {}, {}
    for key, value in overrides.items():
        if key.startswith("dataset."):
            dataset[key[len("dataset."):]] = value
        elif key.startswith("init."):
            init[key[len("init."):]] = value
        else:
            method[key] = value
    return method, dataset, init


def resolve_method_config(owner: str, presets: dict[str, dict], preset: str, overrides: dict[str, str]) -> dict:
    """For dict-configured tools (the transnet trainer): preset over "default", overrides typed like the defaults."""
    if preset not in presets:
        raise HarnessError(f"{owner} has no preset '{preset}'{suggest(preset, list(presets))}; presets: {', '.join(presets)}")
    config = {**presets.get("default", {}), **presets[preset]}
    for key, text in overrides.items():
        if key not in config:
            raise HarnessError(f"{owner} has no option '{key}'{suggest(key, list(config))}; options: {', '.join(sorted(config))}")
        config[key] = coerce_like(key, text, config[key])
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
        options[key] = coerce_like(f"dataset.{key}", text, params[key])
    return options
