"""Typed configs from plain dicts: one generic :func:`from_dict` for every settings dataclass.

A Hydra group file holds exactly the fields of one dataclass (``conf/solver/*.yaml`` ->
:class:`~gwcnn_repro.gw.GWSettings`, ``conf/trainer/*.yaml`` ->
:class:`~gwcnn_repro.train.config.TrainerConfig`, ...), so nothing translates keys: a YAML key
is a constructor argument. :func:`from_dict` refuses an unknown key by its dotted name, checks
each value against the field's annotation (int, float, str, bool, None, tuples, nested
dataclasses, unions of those) and leaves the range checks to the dataclass's ``validate()``.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from collections.abc import Mapping
from typing import Any, TypeVar

from gwcnn_repro.errors import SettingError

T = TypeVar("T")


def from_dict(cls: type[T], data: Mapping[str, Any] | None, prefix: str = "") -> T:
    """An instance of the dataclass ``cls`` from ``data``; missing keys take the defaults.

    Args:
        cls: a dataclass type (nested dataclass fields are built recursively).
        data: its fields by name (``None``: all defaults).
        prefix: the dotted name of ``data`` in the whole config, for the messages.

    Raises:
        SettingError: an unknown key, or a value of the wrong type (the message names the
            key, the value and what is allowed).
    """
    data = dict(data or {})
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls) if f.init]
    unknown = sorted(set(data) - set(names))
    if unknown:
        raise SettingError(
            f"{_join(prefix, unknown[0])}: unknown key; {prefix or 'the config'} has "
            f"{', '.join(names)}"
        )
    kwargs = {k: _coerce(hints[k], v, _join(prefix, k)) for k, v in data.items()}
    return cls(**kwargs)


def to_dict(obj: Any) -> Any:
    """Plain data (dicts, lists, scalars) of a dataclass, as :func:`from_dict` reads it back."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, tuple | list):
        return [to_dict(v) for v in obj]
    return obj


def _join(prefix: str, key: str) -> str:
    return f"{prefix}.{key}" if prefix else key


def _coerce(tp: Any, value: Any, name: str) -> Any:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        options = typing.get_args(tp)
        if value is None and type(None) in options:
            return None
        errors = []
        for opt in options:
            if opt is type(None):
                continue
            try:
                return _coerce(opt, value, name)
            except SettingError as e:
                errors.append(e)
        raise SettingError(f"{name}={value!r}: expected {_describe(tp)}")
    if origin is typing.Literal:
        if value in typing.get_args(tp):
            return value
        raise SettingError(f"{name}={value!r}: expected one of {list(typing.get_args(tp))}")
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise SettingError(f"{name}={value!r}: expected a list")
        args = typing.get_args(tp)
        item = args[0] if args else Any
        return tuple(_coerce(item, v, f"{name}[{i}]") for i, v in enumerate(value))
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, Mapping):
            raise SettingError(f"{name}={value!r}: expected a group of keys")
        return from_dict(tp, value, name)
    if tp is Any:
        return value
    if tp is bool:
        if isinstance(value, bool):
            return value
    elif tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif tp is float:
        if isinstance(value, int | float) and not isinstance(value, bool):
            return float(value)
    elif tp is str:
        if isinstance(value, str):
            return value
    elif tp is type(None):
        if value is None:
            return None
    else:
        return value
    raise SettingError(f"{name}={value!r}: expected {_describe(tp)}")


def _describe(tp: Any) -> str:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_describe(a) for a in typing.get_args(tp))
    if tp is type(None):
        return "null"
    if origin is tuple:
        return "a list"
    if origin is typing.Literal:
        return " or ".join(repr(a) for a in typing.get_args(tp))
    return {int: "an integer", float: "a number", str: "a string", bool: "true/false"}.get(
        tp, getattr(tp, "__name__", str(tp)))
