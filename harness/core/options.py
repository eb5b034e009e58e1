"""Typed method options: one dataclass per method, presets as named partial overrides, checked before a run starts.

A method declares its options as a dataclass subclass of `Options`, one `option(...)` field each:

    @dataclass(frozen=True)
    class SfMOptions(Options):
        n_features: int = option(8000, "SIFT features per image", minimum=1)
        verify: str = option("usac_magsac", "two-view verification", choices=("usac_magsac", "ransac_e", "ransac_f"))

and its presets as `{"default": {}, "seed": {"verify": "ransac_f", ...}}` (partial overrides of the dataclass
defaults; "default" must exist). `resolve_options(cls, presets, preset, overrides)` applies a preset and then the
user's `--set` values (strings from the command line, or typed values from code), checks every value's type, choice
and range, and returns a frozen instance, or raises one `HarnessError` line naming the key. `describe_options` lists
every field's type, default, choices and help for `harness options METHOD`.

Supported field types: bool, int, float, str, `X | None` of those, and `list[int] | list[float] | list[str]`
(written `a,b,c` on the command line). A `float` field accepts ints; a `bool` accepts true/false/1/0/yes/no/on/off.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from dataclasses import dataclass
from typing import Any

from harness.core.errors import HarnessError, suggest

_TRUE = {"1", "true", "yes", "on"}
_FALSE = {"0", "false", "no", "off"}
_NONE = {"none", "null"}


def option(default: Any, help: str, *, choices: tuple | None = None, minimum: float | None = None,
           maximum: float | None = None) -> Any:
    """A dataclass field with a one-line help, optional choices and an inclusive numeric range."""
    meta = {"help": help, "choices": tuple(choices) if choices is not None else None,
            "minimum": minimum, "maximum": maximum}
    if isinstance(default, list):
        return dataclasses.field(default_factory=lambda d=tuple(default): list(d), metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


@dataclass(frozen=True)
class Options:
    """Base of every method's options dataclass (frozen: a resolved configuration does not change mid-run)."""

    def to_dict(self) -> dict:
        """Plain {name: value} (lists copied), for the results JSON and for code that passes a config dict on."""
        return {f.name: (list(v) if isinstance(v := getattr(self, f.name), (list, tuple)) else v)
                for f in dataclasses.fields(self)}

    def __getitem__(self, key: str) -> Any:
        # `options["key"]` keeps dict-style call sites readable; unknown keys fail loudly, as a typo should
        if key not in {f.name for f in dataclasses.fields(self)}:
            raise KeyError(key)
        return getattr(self, key)

    def get(self, key: str, default: Any = None) -> Any:
        return getattr(self, key, default)


@dataclass(frozen=True)
class OptionInfo:
    """One option as `harness options` shows it."""

    name: str
    type: str
    default: Any
    choices: tuple | None
    minimum: float | None
    maximum: float | None
    help: str


def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _split_optional(tp: Any) -> tuple[Any, bool]:
    """(inner type, allows None) for `X | None` / Optional[X]; (tp, False) otherwise."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1 and len(typing.get_args(tp)) == 2:
            return args[0], True
    return tp, False


def type_name(tp: Any) -> str:
    inner, nullable = _split_optional(tp)
    if typing.get_origin(inner) is list:
        (item,) = typing.get_args(inner) or (str,)
        name = f"list[{item.__name__}]"
    else:
        name = getattr(inner, "__name__", str(inner))
    return f"{name} | None" if nullable else name


def _show(value: Any) -> str:
    """A value as typed, or its repr where it holds characters a terminal would not show (a BOM, a tab)."""
    text = str(value)
    return text if text.isprintable() else repr(text)


def _scalar(key: str, value: Any, tp: type) -> Any:
    """`value` (a command-line string or a typed value) as `tp` (bool/int/float/str); HarnessError otherwise."""
    if isinstance(value, str):
        text = value.strip()
        if tp is bool:
            if text.lower() in _TRUE:
                return True
            if text.lower() in _FALSE:
                return False
            raise HarnessError(f"option {key}={_show(value)}: expected bool (true or false)")
        if tp is int:
            try:
                return int(text)
            except ValueError:
                raise HarnessError(f"option {key}={_show(value)}: expected int") from None
        if tp is float:
            try:
                return float(text)
            except ValueError:
                raise HarnessError(f"option {key}={_show(value)}: expected float (a number)") from None
        return value
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise HarnessError(f"option {key}={_show(value)}: expected bool, got {type(value).__name__}")
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        if hasattr(value, "dtype") and getattr(value.dtype, "kind", "") in "iu":  # numpy integers
            return int(value)
        raise HarnessError(f"option {key}={_show(value)}: expected int, got {type(value).__name__}")
    if tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        if hasattr(value, "dtype") and getattr(value.dtype, "kind", "") in "iuf":
            return float(value)
        raise HarnessError(f"option {key}={_show(value)}: expected float, got {type(value).__name__}")
    if tp is str:
        if isinstance(value, str):
            return value
        raise HarnessError(f"option {key}={_show(value)}: expected str, got {type(value).__name__}")
    raise TypeError(f"option {key}: unsupported field type {tp!r}")


def coerce_value(key: str, value: Any, tp: Any) -> Any:
    """`value` converted to the field type `tp` (see the module docstring), or one HarnessError line."""
    inner, nullable = _split_optional(tp)
    if value is None or (isinstance(value, str) and value.strip().lower() in _NONE and inner is not str):
        if nullable:
            return None
        raise HarnessError(f"option {key}: None is not allowed (expected {type_name(tp)})")
    if nullable and inner is str and isinstance(value, str) and value.strip().lower() in _NONE:
        return None
    if typing.get_origin(inner) is list:
        (item,) = typing.get_args(inner) or (str,)
        if isinstance(value, str):
            parts = [p for p in value.split(",") if p.strip()]
        elif isinstance(value, (list, tuple)):
            parts = list(value)
        else:
            raise HarnessError(f"option {key}={_show(value)}: expected a comma-separated list of {item.__name__}")
        return [_scalar(key, p, item) for p in parts]
    return _scalar(key, value, inner)


def _check_field(key: str, value: Any, field: dataclasses.Field) -> None:
    meta = field.metadata
    choices = meta.get("choices")
    items = value if isinstance(value, list) else [value]
    for v in items:
        if v is None:
            continue
        if choices is not None and v not in choices:
            raise HarnessError(f"option {key}={_show(v)}: not one of {', '.join(map(str, choices))}"
                               f"{suggest(str(v), [str(c) for c in choices])}")
        lo, hi = meta.get("minimum"), meta.get("maximum")
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            if v != v or v in (float("inf"), float("-inf")):
                raise HarnessError(f"option {key}={_show(v)}: expected a finite number")
            if lo is not None and v < lo:
                raise HarnessError(f"option {key}={_show(v)}: must be at least {lo}")
            if hi is not None and v > hi:
                raise HarnessError(f"option {key}={_show(v)}: must be at most {hi}")


def resolve_options(cls: type[Options], presets: dict[str, dict], preset: str, overrides: dict[str, Any] | None = None,
                    *, owner: str = "method") -> Options:
    """The preset's values over the dataclass defaults, then `overrides`, each checked; a frozen `cls` instance.

    owner: how errors name the thing configured ("method 'sfm'").
    Raises HarnessError (one line) for an unknown preset, an unknown key, a badly typed value, a value outside its
    choices or range.
    """
    if preset not in presets:
        raise HarnessError(f"{owner} has no preset '{preset}'{suggest(preset, list(presets))}; "
                           f"presets: {', '.join(presets)}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    hints = _hints(cls)
    values: dict[str, Any] = {}
    for source, items in ((f"preset '{preset}'", presets[preset]), ("--set", overrides or {})):
        for key, raw in items.items():
            if key not in fields:
                raise HarnessError(f"{owner} has no option '{key}'{suggest(key, list(fields))}"
                                   f" ({source}); `harness options` lists them")
            values[key] = coerce_value(key, raw, hints[key])
    for key, value in values.items():
        _check_field(key, value, fields[key])
    for key, field in fields.items():  # defaults are checked too: a bad default is a bug worth finding at once
        if key not in values:
            default = field.default_factory() if field.default is dataclasses.MISSING else field.default
            _check_field(key, default, field)
    return cls(**values)


def describe_options(cls: type[Options], presets: dict[str, dict] | None = None) -> list[OptionInfo]:
    """Every option of `cls`, in declaration order, with its type, default, choices, range and help."""
    hints = _hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        default = f.default_factory() if f.default is dataclasses.MISSING else f.default
        out.append(OptionInfo(f.name, type_name(hints[f.name]), default, f.metadata.get("choices"),
                              f.metadata.get("minimum"), f.metadata.get("maximum"), f.metadata.get("help", "")))
    return out


def option_names(cls: type[Options]) -> list[str]:
    return [f.name for f in dataclasses.fields(cls)]


def parse_literal(text: str) -> Any:
    """Best-effort typed value from a string: bool, int, float, none, else the string itself (untyped fields)."""
    low = text.strip().lower()
    if low in ("true", "false"):
        return low == "true"
    if low in _NONE:
        return None
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    return text


def coerce_like(key: str, text: Any, default: Any) -> Any:
    """Convert `text` to the type of `default` (loader keyword options, whose types are their defaults)."""
    if not isinstance(text, str):  # programmatic callers pass typed values
        return text
    if isinstance(default, bool):
        return _scalar(key, text, bool)
    if isinstance(default, int):
        return _scalar(key, text, int)
    if isinstance(default, float):
        return _scalar(key, text, float)
    if isinstance(default, (list, tuple)):
        return type(default)(parse_literal(p) for p in text.split(",") if p.strip())
    if default is None:
        return parse_literal(text)
    return text
