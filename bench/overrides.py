"""`--set FIELD=VALUE` for the benchmarks: config changes from the command line, checked against the config."""

from __future__ import annotations

import dataclasses


def parse_overrides(items: list[str], config_class: type) -> dict:
    """FIELD=VALUE items as a dict of typed values; an unknown field is an error that lists the known ones."""
    known = {f.name for f in dataclasses.fields(config_class)}
    changes = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or name not in known:
            raise SystemExit(f"--set {item!r}: expected FIELD=VALUE with FIELD one of {sorted(known)}")
        changes[name] = _value(value)
    return changes


def _value(text: str):
    """An int, a float, true/false, none, a tuple of ints (hidden=64,64), or the string itself."""
    words = {"true": True, "false": False, "none": None}
    if text.lower() in words:
        return words[text.lower()]
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return tuple(int(v) for v in text.split(",")) if "," in text else text
