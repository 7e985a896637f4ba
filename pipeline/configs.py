"""Stage configs: command-line options generated from the dataclasses, and their validation.

A config field ``materials: int | None = None`` with a docstring below it becomes the option
``--materials N`` whose help text is that docstring; ``bool`` fields become ``--flag/--no-flag``.

The annotations are also what a config is checked against when it is built (:func:`check_config`,
called from each stage config's ``__post_init__``): ``Literal[...]`` choices and numeric ranges
(``Annotated[float, Range(gt=0)]``, or the aliases :data:`PositiveInt`, :data:`Fraction`, ...).
"""
from __future__ import annotations

import argparse
import ast
import dataclasses
import functools
import inspect
import numbers
import os
import textwrap
import types
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import numpy as np


@functools.cache
def field_docs(cls) -> dict[str, str]:
    """Attribute docstrings of a dataclass (the string literal right after each field)."""
    try:
        source = textwrap.dedent(inspect.getsource(cls))
    except (OSError, TypeError):
        return {}
    body = ast.parse(source).body[0].body
    docs = {}
    for node, following in zip(body, body[1:]):
        if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)
                and isinstance(following, ast.Expr) and isinstance(following.value, ast.Constant)
                and isinstance(following.value.value, str)):
            docs[node.target.id] = " ".join(following.value.value.split())
    return docs


def _members(annotation) -> list:
    """The members of a union annotation (``int | None`` -> [int, NoneType]); others: [annotation]."""
    if typing.get_origin(annotation) in (typing.Union, types.UnionType):
        return list(typing.get_args(annotation))
    return [annotation]


def _literals(annotation) -> list:
    """The values of every ``Literal[...]`` in an annotation (``int | Literal["auto"]`` -> ["auto"])."""
    return [value for member in _members(annotation) if typing.get_origin(member) is typing.Literal
            for value in typing.get_args(member)]


def _parser_for(annotation, default):
    """A function turning a command-line string into the field's type.

    Values that do not parse as any of the field's types are passed on unchanged: the config's
    validation (:func:`check_config`) says what is allowed, in one place.
    """
    if typing.get_origin(annotation) is tuple:  # tuple[float, ...]: comma-separated values
        element = (typing.get_args(annotation) or (str,))[0]

        def parse_tuple(text: str):
            try:
                return tuple(element(x) for x in text.split(","))
            except ValueError:
                raise argparse.ArgumentTypeError(
                    f"cannot read {text!r} as comma-separated {element.__name__} values") from None
        return parse_tuple
    members = _members(annotation)
    literals = {str(value): value for value in _literals(annotation)}
    kinds = {typing.get_origin(m) or m for m in members if typing.get_origin(m) is not typing.Literal}

    def parse(text: str):
        if text in literals:
            return literals[text]
        if text.lower() == "none" and type(None) in kinds:
            return None
        for kind in (bool, int, float, Path, tuple, str):
            if kind not in kinds:
                continue
            try:
                if kind is bool:
                    return text.lower() in ("1", "true", "yes", "on")
                if kind is tuple:  # tuple[float, ...] | None
                    return tuple(float(x) for x in text.split(","))
                return kind(text)
            except ValueError:
                continue
        if literals:  # not one of the choices: the config's validation names them
            for kind in {type(value) for value in literals.values()} - {str}:
                try:
                    return kind(text)
                except ValueError:
                    continue
            return text
        raise argparse.ArgumentTypeError(f"cannot read {text!r} as {annotation}")
    return parse


def add_config_options(parser: argparse.ArgumentParser, config_cls, prefix: str = "",
                       skip: tuple[str, ...] = ()) -> None:
    """Add one option per field of ``config_cls`` (``--<prefix><field-name>``)."""
    group = parser.add_argument_group(f"{prefix.rstrip('-') or config_cls.__module__.rsplit('.', 1)[-1]} options")
    for field in dataclasses.fields(config_cls):
        if field.name not in skip:
            add_field_option(group, config_cls, field.name, prefix=prefix)


def add_field_option(parser, config_cls, name: str, prefix: str = "", option: str | None = None,
                     dest: str | None = None, help: str | None = None, metavar: str | None = None) -> None:
    """Add the option of one field of ``config_cls`` (default ``--<prefix><field-name>``).

    The help text is ``help`` or else the field's docstring, with its choices and default; ``%``
    in it is escaped (argparse formats help texts with ``%``). The parsed value lands in ``dest``
    (default ``<prefix><field_name>``, what :func:`config_from_args` reads), None when not given.
    """
    field = {f.name: f for f in dataclasses.fields(config_cls)}[name]
    hint = typing.get_type_hints(config_cls)[name]
    option = option or f"--{prefix}{name.replace('_', '-')}"
    dest = dest or f"{prefix.replace('-', '_')}{name}"
    default = field.default if field.default is not dataclasses.MISSING else field.default_factory()
    choices = _literals(hint)
    only_choices = bool(choices) and len(_members(hint)) == 1
    extra = f"; one of {', '.join(map(str, choices))}" if only_choices else ""
    metavar = metavar or ("{" + ",".join(map(str, choices)) + "}" if only_choices else name.upper())
    text = help if help is not None else field_docs(config_cls).get(name, "")
    help_text = f"{text} (default: {default}{extra})".replace("%", "%%")
    if hint is bool:
        parser.add_argument(option, dest=dest, action=argparse.BooleanOptionalAction, default=None, help=help_text)
    else:
        parser.add_argument(option, dest=dest, type=_parser_for(hint, default), default=None,
                            metavar=metavar, help=help_text)


def config_from_args(config_cls, args: argparse.Namespace, prefix: str = "", **overrides):
    """Build a config from parsed options; options not given keep the dataclass defaults."""
    values = {}
    for field in dataclasses.fields(config_cls):
        value = getattr(args, f"{prefix.replace('-', '_')}{field.name}", None)
        if value is not None:
            values[field.name] = value
    values.update(overrides)
    return config_cls(**values)


# --------------------------------------------------------------------------- validation
@dataclass(frozen=True)
class Range:
    """Bounds of a numeric field, read from its annotation: ``Annotated[float, Range(gt=0)]``.

    ``ge``/``gt`` are the lower bound (inclusive / exclusive), ``le``/``lt`` the upper one;
    None: unbounded on that side.
    """

    ge: float | None = None
    gt: float | None = None
    le: float | None = None
    lt: float | None = None

    def __contains__(self, value) -> bool:
        return ((self.ge is None or value >= self.ge) and (self.gt is None or value > self.gt)
                and (self.le is None or value <= self.le) and (self.lt is None or value < self.lt))

    def __str__(self) -> str:
        bounds = [f"{op} {bound:g}" for op, bound in ((">=", self.ge), (">", self.gt), ("<=", self.le), ("<", self.lt))
                  if bound is not None]
        return " and ".join(bounds)


#: Annotations of the usual numeric fields (``workers: PositiveInt = 4``).
PositiveInt = Annotated[int, Range(ge=1)]
NonNegativeInt = Annotated[int, Range(ge=0)]
PositiveFloat = Annotated[float, Range(gt=0)]
NonNegativeFloat = Annotated[float, Range(ge=0)]
Fraction = Annotated[float, Range(ge=0, le=1)]

_KIND_NAMES = {int: "an integer", float: "a number", str: "a string", bool: "true or false", Path: "a path"}


def _accepts(hint, value) -> bool:
    """Whether ``value`` is allowed by the annotation ``hint`` (types, ``Literal``, ``Range``)."""
    origin = typing.get_origin(hint)
    if origin is Annotated:
        base, *extras = typing.get_args(hint)
        return _accepts(base, value) and all(value in r for r in extras if isinstance(r, Range))
    if origin in (typing.Union, types.UnionType):
        return any(_accepts(member, value) for member in typing.get_args(hint))
    if origin is typing.Literal:
        return any(value == choice and type(value) is type(choice) for choice in typing.get_args(hint))
    if origin is tuple:
        element = (typing.get_args(hint) or (typing.Any,))[0]
        return isinstance(value, (tuple, list)) and all(_accepts(element, v) for v in value)
    if hint is type(None):
        return value is None
    if hint is bool:
        return isinstance(value, (bool, np.bool_))
    if hint is int:
        return isinstance(value, numbers.Integral) and not isinstance(value, (bool, np.bool_))
    if hint is float:
        return isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))
    if hint is str:
        return isinstance(value, str)
    if hint is Path:
        return isinstance(value, (str, os.PathLike))
    return True  # other annotations are not checked


def _describe(hint) -> str:
    """What the annotation allows, in words: ``an integer >= 1 or 'auto'``."""
    origin = typing.get_origin(hint)
    if origin is Annotated:
        base, *extras = typing.get_args(hint)
        ranges = " and ".join(str(r) for r in extras if isinstance(r, Range))
        return f"{_describe(base)} {ranges}".rstrip()
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_describe(member) for member in typing.get_args(hint))
    if origin is typing.Literal:
        choices = typing.get_args(hint)
        return repr(choices[0]) if len(choices) == 1 else "one of " + ", ".join(map(repr, choices))
    if origin is tuple:
        element = (typing.get_args(hint) or (typing.Any,))[0]
        return f"a sequence, each {_describe(element)}"
    if hint is type(None):
        return "None"
    return _KIND_NAMES.get(hint, getattr(hint, "__name__", str(hint)))


@functools.cache
def _hints(config_cls) -> dict:
    return typing.get_type_hints(config_cls, include_extras=True)


def check_config(config, error: type[Exception] = ValueError, stage: str | None = None) -> None:
    """Check every field of a config dataclass against its annotation (call from ``__post_init__``).

    ``Literal[...]`` fields must hold one of the choices, numbers must be numbers within their
    ``Range`` (``Annotated[float, Range(gt=0)]``), ``X | None`` also takes None; fields with
    other annotations are not checked.

    Raises
    ------
    error (the stage's :class:`~pipeline.errors.StageError` subclass) naming the stage, the
    field, the value and what is allowed, e.g. ``fit: projection = 'surfac': expected one of
    'auto', 'surface', 'texture'``.
    """
    hints = _hints(type(config))
    where = f"{stage}: " if stage else f"{type(config).__name__}: "
    for field in dataclasses.fields(config):
        value = getattr(config, field.name)
        if not _accepts(hints[field.name], value):
            raise error(f"{where}{field.name} = {value!r}: expected {_describe(hints[field.name])}")


def with_overrides(config_cls, overrides: dict, error: type[Exception] = ValueError, stage: str | None = None,
                   base=None):
    """``config_cls`` (or ``base`` with some fields replaced) from a dict of field values.

    Raises
    ------
    error naming the stage and the unknown field, with the fields there are.
    """
    names = [f.name for f in dataclasses.fields(config_cls)]
    unknown = sorted(set(overrides) - set(names))
    if unknown:
        raise error(f"{stage or config_cls.__name__}: no option {', '.join(map(repr, unknown))}; "
                    f"options: {', '.join(names)}")
    return dataclasses.replace(base, **overrides) if base is not None else config_cls(**overrides)
