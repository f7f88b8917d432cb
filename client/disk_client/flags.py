"""Command-line flags derived from pydantic fields: one flag per field, its type, its choices (from
``Literal`` types), its limits, default and help (with the environment variable where the model is
a settings class with an ``env_prefix``). ``disk rollout``, ``disk serve`` and ``disk-client
rollout`` declare no setting of their own: they derive them from :class:`~disk_client.protocol.DiskConfig`,
the request model and the service settings, and the models validate what was given (errors through
:func:`~disk_client.errors.describe_validation_error`, naming the flag). A model is a pydantic model
or a pydantic dataclass (the client's :class:`~disk_client.gateway.RetryPolicy`)."""

from __future__ import annotations

import argparse
import types
import typing
from collections.abc import Iterable, Mapping
from typing import Any, Union

import annotated_types as at
from pydantic import BaseModel
from pydantic.fields import FieldInfo
from pydantic_core import PydanticUndefined

# a pydantic model or a pydantic dataclass (both declare their fields as FieldInfo)
Model = type[Any]


def _unwrap(annotation: Any) -> Any:
    """``Optional[X]`` -> ``X``."""
    if typing.get_origin(annotation) in (Union, types.UnionType):
        args = [a for a in typing.get_args(annotation) if a is not type(None)]
        if len(args) == 1:
            return args[0]
    return annotation


def fields_of(model: Model) -> dict[str, FieldInfo]:
    """The fields of a pydantic model, or of a pydantic dataclass (which has no ``model_fields``)."""
    fields = getattr(model, "model_fields", None)
    return fields if fields is not None else model.__pydantic_fields__


def field_name(model: Model, name: str) -> str:
    """The name a field has on the wire (its alias: ``lambda_`` -> ``lambda``)."""
    return fields_of(model)[name].alias or name


def flag_of(name: str) -> str:
    return "--" + name.replace("_", "-")


def limits_text(metadata: Iterable[Any]) -> str:
    parts = []
    for m in metadata:
        for cls, op in ((at.Ge, ">="), (at.Gt, ">"), (at.Le, "<="), (at.Lt, "<")):
            if isinstance(m, cls):
                parts.append(f"{op} {getattr(m, next(iter(cls.__dataclass_fields__)))}")
        if isinstance(m, at.MinLen) and m.min_length:
            parts.append(f"at least {m.min_length} character{'s' if m.min_length > 1 else ''}")
        if isinstance(m, at.MaxLen):
            parts.append(f"at most {m.max_length} characters")
    return ", ".join(parts)


def field_kwargs(
    model: Model,
    name: str,
    default: Any = PydanticUndefined,
    env_prefix: str | None = None,
    required: bool = False,
) -> dict:
    """The ``add_argument`` keywords of one field (``default`` shown in the help: the field's own
    unless given, e.g. the value the environment set)."""
    f = fields_of(model)[name]
    ann = _unwrap(f.annotation)
    kw: dict = {"dest": name, "default": argparse.SUPPRESS}
    if typing.get_origin(ann) is typing.Literal:
        choices = list(typing.get_args(ann))
        kw.update(choices=choices, type=type(choices[0]))
    elif ann is bool:
        kw["action"] = argparse.BooleanOptionalAction
    elif ann in (int, float, str):
        kw.update(type=ann, metavar=field_name(model, name).upper())
    else:
        raise TypeError(f"{model.__name__}.{name}: no flag for type {f.annotation!r}")
    shown = f.default if default is PydanticUndefined else default
    secret = isinstance(f.json_schema_extra, dict) and f.json_schema_extra.get("secret")
    if required:
        notes = ["required"]
    elif shown in (None, PydanticUndefined, ""):
        notes = ["default: none"]
    else:  # a value that may hold a credential is not shown
        notes = ["default: set, not shown" if secret else f"default: {shown!r}"]
    if env_prefix:
        notes.append(f"env {env_prefix.upper()}{name.upper()}")
    limits = limits_text(f.metadata)
    help_text = (f.description or "").replace("%", "%%")
    kw["help"] = " ".join(x for x in (help_text, f"[{limits}]" if limits else "", f"({'; '.join(notes)})") if x)
    return kw


def add_model_flags(
    parser,
    model: Model,
    names: Iterable[str] | None = None,
    *,
    defaults: BaseModel | None = None,
    flags: Mapping[str, str] | None = None,
    required: Iterable[str] = (),
    **extra: dict,
) -> dict[str, str]:
    """One flag per field of ``model`` (``names``: those fields, default all) on ``parser`` (a parser
    or an argument group). ``defaults``: an instance whose values the help shows; ``flags``: a flag
    other than ``--field-name`` for some fields; ``extra``: per field more ``add_argument`` keywords.
    Returns ``{flag: field}`` for :func:`given` and for naming fields in errors."""
    config = getattr(model, "model_config", None) or getattr(model, "__pydantic_config__", {})
    env_prefix = typing.cast("str | None", config.get("env_prefix"))
    out = {}
    for name in names if names is not None else fields_of(model):
        flag = (flags or {}).get(name) or flag_of(field_name(model, name))
        default = getattr(defaults, name) if defaults is not None else PydanticUndefined
        kw = field_kwargs(model, name, default, env_prefix, required=name in required)
        if "metavar" in kw and name in (flags or {}):
            kw["metavar"] = flag.lstrip("-").replace("-", "_").upper()
        if name in required:
            kw.update(required=True)
            kw.pop("default")
        kw.update(extra.get(name, {}))
        parser.add_argument(flag, **kw)
        out[flag] = name
    return out


def given(args: argparse.Namespace, flags: Mapping[str, str], model: Model | None = None) -> dict:
    """The fields set on the command line (by wire name when ``model`` is given: ``lambda``)."""
    out = {}
    for name in flags.values():
        if hasattr(args, name):
            out[field_name(model, name) if model is not None else name] = getattr(args, name)
    return out


def namer(*flag_maps: Mapping[str, str], model: Model | None = None):
    """A path -> flag function for :func:`~disk_client.errors.describe_validation_error`."""
    by_field = {}
    for m in flag_maps:
        for flag, name in m.items():
            by_field[name] = flag
            if model is not None and name in fields_of(model):
                by_field[field_name(model, name)] = flag
    return lambda path: by_field.get(path, path)
