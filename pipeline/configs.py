"""Stage configs <-> command-line options, generated from the dataclasses one to one.

A config field ``materials: int | None = None`` with a docstring below it becomes the option
``--materials N`` whose help text is that docstring; ``bool`` fields become ``--flag/--no-flag``.
"""
from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import textwrap
import typing
from pathlib import Path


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


def _parser_for(annotation, default):
    """A function turning a command-line string into the field's type."""
    if typing.get_origin(annotation) is tuple:  # tuple[float, ...]: comma-separated values
        element = (typing.get_args(annotation) or (str,))[0]

        def parse_tuple(text: str):
            try:
                return tuple(element(x) for x in text.split(","))
            except ValueError:
                raise argparse.ArgumentTypeError(
                    f"cannot read {text!r} as comma-separated {element.__name__} values") from None
        return parse_tuple
    hints = typing.get_args(annotation) or (annotation,)
    hints = [h for h in hints if h is not type(None)]
    kinds = set()
    for hint in hints:
        origin = typing.get_origin(hint) or hint
        kinds.add(origin if isinstance(origin, type) else str)

    def parse(text: str):
        if text.lower() in ("none", "auto") and (type(None) in typing.get_args(annotation) or str in kinds):
            if text.lower() == "none":
                return None
        for kind in (bool, int, float, Path, tuple, str):
            if kind not in kinds:
                continue
            try:
                if kind is bool:
                    return text.lower() in ("1", "true", "yes", "on")
                if kind is tuple:
                    return tuple(float(x) for x in text.split(","))
                return kind(text)
            except ValueError:
                continue
        raise argparse.ArgumentTypeError(f"cannot read {text!r} as {annotation}")
    return parse


def add_config_options(parser: argparse.ArgumentParser, config_cls, prefix: str = "",
                       skip: tuple[str, ...] = ()) -> None:
    """Add one option per field of ``config_cls`` (``--<prefix><field-name>``)."""
    docs = field_docs(config_cls)
    hints = typing.get_type_hints(config_cls)
    group = parser.add_argument_group(f"{prefix.rstrip('-') or config_cls.__module__.rsplit('.', 1)[-1]} options")
    for field in dataclasses.fields(config_cls):
        if field.name in skip:
            continue
        option = f"--{prefix}{field.name.replace('_', '-')}"
        default = field.default if field.default is not dataclasses.MISSING else field.default_factory()
        help_text = f"{docs.get(field.name, '')} (default: {default})"
        dest = f"{prefix.replace('-', '_')}{field.name}"
        if hints[field.name] is bool:
            group.add_argument(option, dest=dest, action=argparse.BooleanOptionalAction, default=None, help=help_text)
        else:
            group.add_argument(option, dest=dest, type=_parser_for(hints[field.name], default), default=None,
                               metavar=field.name.upper(), help=help_text)


def config_from_args(config_cls, args: argparse.Namespace, prefix: str = "", **overrides):
    """Build a config from parsed options; options not given keep the dataclass defaults."""
    values = {}
    for field in dataclasses.fields(config_cls):
        value = getattr(args, f"{prefix.replace('-', '_')}{field.name}", None)
        if value is not None:
            values[field.name] = value
    values.update(overrides)
    return config_cls(**values)
