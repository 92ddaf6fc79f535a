"""Typed ``key=value`` overrides for the frozen dataclass configs of every stage."""

from __future__ import annotations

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
            raise ValueError(f"unknown setting {key!r}; known: {', '.join(known)}")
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
        updates[key] = value
    return type(config)(**{**asdict(config), **updates})
