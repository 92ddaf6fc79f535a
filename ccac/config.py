"""Typed ``key=value`` overrides for the frozen dataclass configs of every stage."""

from __future__ import annotations

import math
from dataclasses import asdict, fields


def apply_overrides(config, overrides: list[str]):
    """Return a copy of a dataclass config with ``key=value`` strings applied (typed, checked)."""
    known = {f.name: f for f in fields(config)}
    updates = {}
    for item in overrides:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep:
            raise ValueError(f"override {item!r} is not KEY=VALUE")
        if key not in known:
            # A config class may say where a setting it lacks lives (CCAC's departures).
            hint = getattr(type(config), "UNKNOWN_SETTING_HINT", "")
            raise ValueError(f"unknown setting {key!r}; known: {', '.join(known)}{hint}")
        default = getattr(config, key)
        try:
            if text.strip().lower() in ("none", "null") and "None" in str(known[key].type):
                value = None
            elif isinstance(default, bool):
                if text.lower() not in ("true", "false", "1", "0"):
                    raise ValueError(text)
                value = text.lower() in ("true", "1")
            elif isinstance(default, int):
                value = int(text)
            elif isinstance(default, float) or "float" in str(known[key].type):
                value = float(text)
            else:
                value = text
        except ValueError:
            raise ValueError(f"setting {key!r}: cannot read {text!r} as {type(default).__name__}") from None
        if isinstance(value, float) and not math.isfinite(value):
            raise ValueError(f"setting {key!r}: {text!r} is not a finite number")
        updates[key] = value
    return type(config)(**{**asdict(config), **updates})


def describe(config_class) -> str:
    """One line per setting of a dataclass config: name, default and the comment written
    beside the field in its source (where each setting is documented, once). Inherited fields
    come first, as in the dataclass."""
    import inspect
    import re

    comments: dict[str, str] = {}
    for klass in reversed(config_class.__mro__):
        try:
            source = inspect.getsource(klass)
        except (OSError, TypeError):
            continue
        for match in re.finditer(r"^\s+(\w+): [^=\n]+=[^#\n]*#\s*(.+)$", source, re.MULTILINE):
            comments[match.group(1)] = match.group(2).strip()
    defaults = config_class()
    rows = [(f.name, repr(getattr(defaults, f.name)), comments.get(f.name, ""))
            for f in fields(config_class)]
    width = max(len(name) + len(default) for name, default, _ in rows) + 3
    return "\n".join((f"  {name} = {default}".ljust(width + 2) + f"  {comment}").rstrip()
                     for name, default, comment in rows)


def check_positive(**values: int | None) -> None:
    """ValueError naming the first of ``values`` (None: not set) that is not positive."""
    for name, value in values.items():
        if value is not None and value <= 0:
            raise ValueError(f"{name} must be positive, got {value}")
