"""A study's command line from its dataclass of arguments: one ``--field-name`` flag per field.

    a = parse_args(Args, doc=__doc__)   # python -m experiments.x --window-len 20 --no-progress-bar

How each field's type becomes a flag:

- ``bool``: ``--flag`` / ``--no-flag``;
- ``Literal["a", "b"]``: one of those values;
- ``tuple[int, ...]`` (or of another type here): any number of values, ``--net-arch 64 64``; none gives ``()``;
- ``X | None``: a value of X, or ``none`` for None;
- ``int``, ``float``, ``str`` (any type that takes a string): one value.
"""

from __future__ import annotations

import argparse
import dataclasses
import types
import typing
from collections.abc import Callable, Sequence
from typing import Any, Literal, TypeVar

T = TypeVar("T")


def parse_args(
    cls: type[T],
    argv: Sequence[str] | None = None,
    defaults: dict[str, Any] | None = None,
    doc: str | None = None,
) -> T:
    """Parses ``argv`` (default: ``sys.argv[1:]``) into an instance of the dataclass ``cls``.

    Args:
        cls: the dataclass of arguments; its fields' defaults are the flags' defaults.
        argv: the command line, without the program name.
        defaults: overrides of field defaults (a study's own output folder, say).
        doc: the ``--help`` text (the script's docstring).
    """
    parser = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    hints = typing.get_type_hints(cls)  # real types, not the strings postponed annotations leave
    tuples = []
    for f in dataclasses.fields(cls):  # type: ignore[arg-type]
        flag, kind = "--" + f.name.replace("_", "-"), hints[f.name]
        default = _default(f, defaults or {})
        given = {"required": True} if default is dataclasses.MISSING else {"default": default}
        if kind is bool:
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, **given)
            continue
        if typing.get_origin(kind) is tuple:
            tuples.append(f.name)
        parser.add_argument(flag, **given, **_value(kind, f.name))
    values = vars(parser.parse_args(argv))
    for name in tuples:
        values[name] = tuple(values[name])
    return cls(**values)


def _default(f: dataclasses.Field[Any], defaults: dict[str, Any]) -> Any:
    """The flag's default: the override, else the field's default (or factory's value), else MISSING."""
    if f.name in defaults:
        return defaults[f.name]
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return f.default


def _value(kind: Any, name: str) -> dict[str, Any]:
    """``add_argument``'s type, choices and nargs for a field of type ``kind``."""
    if typing.get_origin(kind) is tuple:
        item, *rest = typing.get_args(kind)
        if rest != [Ellipsis]:
            raise TypeError(f"field {name}: a tuple argument is tuple[X, ...], got {kind}")
        return {**_scalar(item, name), "nargs": "*"}
    return _scalar(kind, name)


def _scalar(kind: Any, name: str) -> dict[str, Any]:
    """``add_argument``'s type (and choices) for one value of type ``kind``."""
    args = typing.get_args(kind)
    if typing.get_origin(kind) in (typing.Union, types.UnionType) and type(None) in args:
        (inner,) = (a for a in args if a is not type(None))
        one = _scalar(inner, name)
        convert: Callable[[str], Any] = one["type"]
        out: dict[str, Any] = {"type": lambda s: None if s.lower() == "none" else convert(s)}
        if "choices" in one:
            out["choices"] = [*one["choices"], None]
        return out
    if typing.get_origin(kind) is Literal:
        return {"type": type(args[0]), "choices": list(args)}
    if typing.get_origin(kind) is not None or not callable(kind):
        raise TypeError(
            f"field {name}: no command-line form for {kind}; use a scalar, Literal, tuple or X | None"
        )
    return {"type": kind}
