"""Type checking of recipe values: each field of a :mod:`vega_hf.training.config` section against its own
annotation, so a wrongly typed value (``lr: [1, 2]``) raises a ValueError naming the field and what it takes.
"""

from __future__ import annotations

import math

_TAKES = {"float": "a number", "int": "an integer", "bool": "true or false", "str": "a string", "dict": "a mapping"}

_PLURAL = {"float": "numbers", "int": "integers", "str": "strings"}

_KINDS = {bool: "a boolean", int: "an integer", float: "a number", str: "the string", list: "a list", tuple: "a list",
          dict: "a mapping"}


def coerce_field(name: str, type_name: str, value):
    """``value`` checked against the field annotation ``type_name`` (``"int | None"``, ``"tuple[str, ...]"``,
    ...) and converted where YAML leaves a number as text (YAML 1.1 reads ``1e-3`` as a string). Anything else
    raises ``ValueError("<section.key> must be <what it takes>, got <what it got>")``."""
    base = type_name.replace(" | None", "")
    nullable = base != type_name
    if value is None and nullable:
        return None
    converted = _convert(name, base, value)
    if converted is _WRONG:
        quote = base == "str" and isinstance(value, bool)
        hint = " (YAML reads yes/no/on/off as booleans: quote the word)" if quote else ""
        raise ValueError(f"{name} must be {_takes(base)}{' or null' if nullable else ''}, got {shown(value)}{hint}")
    return converted

_WRONG = object()  # _convert's answer for a value of the wrong type (None is a value: `ema.decay: null`)


def _convert(name: str, base: str, value):
    """``value`` as type ``base``, or ``_WRONG``; a tuple's bad element raises, naming ``name[i]``."""
    if base.startswith("tuple["):
        items = _tuple_items(base)
        # A string is iterable too: `modules_to_save: act2embed` must not become a tuple of letters.
        if not isinstance(value, (list, tuple)) or (items[-1] != "..." and len(value) != len(items)):
            return _WRONG
        types = [items[0]] * len(value) if items[-1] == "..." else items
        return tuple(coerce_field(f"{name}[{i}]", t, v) for i, (t, v) in enumerate(zip(types, value)))
    if value is None or isinstance(value, bool) != (base == "bool"):  # bool is an int: `batch_size: true` is no 1
        return _WRONG
    if base in ("float", "int") and isinstance(value, str):
        try:
            value = float(value) if base == "float" else int(value)
        except ValueError:
            return _WRONG
    if base == "float":
        if not isinstance(value, (int, float)):
            return _WRONG
        try:
            number = float(value)  # an int is a fine float ...
        except OverflowError:  # ... unless it is an integer literal beyond any float
            return _WRONG
        return _WRONG if math.isnan(number) else number  # NaN passes every `lr <= 0` check
    if base == "int":
        return value if isinstance(value, int) else _WRONG  # 2.5 steps is no integer, nor 2.0 quietly
    return value if isinstance(value, {"bool": bool, "str": str, "dict": dict}[base]) else _WRONG


def _tuple_items(base: str) -> list[str]:
    return [t.strip() for t in base[len("tuple["):-1].split(",")]


def _takes(base: str) -> str:
    """What a field of type ``base`` takes, in words."""
    if not base.startswith("tuple["):
        return _TAKES[base]
    items = _tuple_items(base)
    return f"a list of {_PLURAL[items[0]]}" if items[-1] == "..." else f"a list of {len(items)} {_PLURAL[items[0]]}"


def shown(value) -> str:
    """``value`` with its YAML kind, shortened: ``a list [1, 2]``, ``the string 'ten'``, ``a boolean false``."""
    if value is None:
        return "null"
    text = str(value).lower() if isinstance(value, bool) else repr(value)
    text = text if len(text) <= 60 else text[:57] + "..."
    return f"{_KINDS.get(type(value), type(value).__name__)} {text}"
