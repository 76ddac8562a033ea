"""One override syntax for every command: ``--set section.field=value``.

A command's settings form a tree: named sections, each a pydantic model whose fields are
the settings (type, bounds, default, description), and perhaps a few fields at the root.
An override walks the tree by its dotted path and validates the value by the field's
type: numbers, booleans, strings and choices as written (``lr=1e-3``, ``clip_value=false``,
``critic=mc``, ``robot=null`` where a field may be empty); lists and dicts as JSON, for
fields of that type only (``net_arch=[64, 64]``).

A ``Tree`` maps a name to a section (a pydantic model class, or a mapping of names to
fields when a section shows only some of a model's fields) or to one field (a pydantic
``FieldInfo``).
"""

from __future__ import annotations

import json
import shlex
import types
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from inspect import isclass
from typing import Annotated, Any, Union, get_args, get_origin

from pydantic import AllowInfNan, BaseModel, TypeAdapter, ValidationError
from pydantic.fields import FieldInfo

from lssm_cli.errors import UsageError

Tree = Mapping[str, Any]
"""name -> section (a pydantic model class or a mapping name -> field) or field (FieldInfo)."""

Legacy = Callable[[str, Any], "list[tuple[str, Any]] | None"]
"""An old spelling ``key``, ``value`` (decoded as JSON where it parses, as it was then) ->
the new paths and values, or None where ``key`` was never a setting."""

STRUCTURED = (list, tuple, dict, set, frozenset)


@dataclass(frozen=True)
class Assignment:
    """One override: ``path`` (dotted) and ``value`` (the text given, or with ``typed`` a
    value already decoded)."""

    path: str
    value: Any
    typed: bool = False


def split(item: str, what: str = "--set", form: str = "section.field=value") -> tuple[str, str]:
    """``"a.b=v"`` -> ``("a.b", "v")``; anything else is a usage error."""
    key, sep, value = item.partition("=")
    if not sep or not key.strip():
        raise UsageError(f"{what} must look like {form}, got {item!r}")
    return key.strip(), value.strip()


def spelling(path: str, value: Any, what: str = "--set") -> str:
    """The command-line spelling of ``path`` set to ``value`` (quoted for a shell)."""
    text = value if isinstance(value, str) else json.dumps(value)
    return f"{what} {shlex.quote(f'{path}={text}')}"


def assignments(
    items: Iterable[str] | None,
    tree: Tree,
    legacy: Legacy | None = None,
    on_deprecated: Callable[[str], None] | None = None,
    what: str = "--set",
) -> list[Assignment]:
    """Split ``items`` and rewrite old spellings (a key ``legacy`` knows that does not name a
    field of ``tree``) to their paths, telling ``on_deprecated`` the new spelling."""
    out: list[Assignment] = []
    for item in items or []:
        key, raw = split(item, what)
        head = key.split(".", 1)[0]
        if head in tree and ("." in key or _fields(tree[head]) is None):
            out.append(Assignment(key, raw))
            continue
        new = legacy(key, _decode(raw)) if legacy is not None else None
        if new is None:
            out.append(Assignment(key, raw))  # reported by ``field_at``
            continue
        if on_deprecated is not None:
            on_deprecated(f"{what} {item} is deprecated; use " + " ".join(spelling(p, v, what) for p, v in new))
        out += [Assignment(p, v, typed=True) for p, v in new]
    return out


def _decode(raw: str) -> Any:
    try:
        return json.loads(raw)
    except json.JSONDecodeError:
        return raw


def field_at(tree: Tree, path: str, what: str = "--set") -> FieldInfo:
    """The field ``path`` names in ``tree``; a usage error naming the path where it names
    no setting."""
    parts = path.split(".")
    node: Any = tree
    for i, part in enumerate(parts):
        here = ".".join(parts[:i])
        fields = _fields(node)
        if fields is None:
            raise UsageError(f"{what} {path}: {here} is a setting, not a section")
        if part not in fields:
            whose = f"{here} has no setting" if here else "no section or setting"
            raise UsageError(f"{what} {path}: {whose} {part!r} (known: {', '.join(fields)})")
        node = fields[part]
    fields = _fields(node)
    if fields is not None:
        raise UsageError(f"{what} {path}: a section, not a setting; set its fields ({what} {path}.FIELD=VALUE: {', '.join(fields)})")
    return node


def _named(what: str, path: str) -> str:
    return f"{what} {path}" if what else path


def _fields(node: Any) -> Mapping[str, Any] | None:
    """The named children of a section (a model class, a mapping, a field holding a model)."""
    if isinstance(node, FieldInfo):
        node = _model(node.annotation)
    if isclass(node) and issubclass(node, BaseModel):
        return node.model_fields
    if isinstance(node, Mapping):
        return node
    return None


def _model(annotation: Any) -> type[BaseModel] | None:
    return annotation if isclass(annotation) and issubclass(annotation, BaseModel) else None


def _structured(tp: Any) -> bool:
    """Whether values of type ``tp`` are written as JSON (lists, dicts, models)."""
    origin = get_origin(tp)
    if origin is Annotated:
        return _structured(get_args(tp)[0])
    if origin is Union or origin is types.UnionType:
        return any(_structured(a) for a in get_args(tp) if a is not type(None))
    return (origin or tp) in STRUCTURED or _model(tp) is not None


def _floats(tp: Any) -> bool:
    """Whether ``tp`` is float (or an optional float)."""
    return tp is float or ((get_origin(tp) is Union or get_origin(tp) is types.UnionType)
                           and float in get_args(tp) and all(a in (float, type(None)) for a in get_args(tp)))


def _nullable(tp: Any) -> bool:
    origin = get_origin(tp)
    return tp is None or tp is type(None) or ((origin is Union or origin is types.UnionType) and type(None) in get_args(tp))


def coerce(field: FieldInfo, value: Any, path: str, typed: bool = False, what: str = "--set") -> Any:
    """``value`` validated by the type and bounds of ``field``: a text (``typed`` False) as
    its type reads it (JSON for lists and dicts), or a decoded value as it is."""
    finite = [AllowInfNan(False)] if _floats(field.annotation) else []  # as every settings model is
    tp = Annotated[(field.annotation, *finite, *field.metadata)] if finite or field.metadata else field.annotation
    adapter = TypeAdapter(tp)
    try:
        if typed:
            return adapter.validate_python(value)
        if value == "null" and _nullable(field.annotation):
            return None
        if _structured(field.annotation):
            return adapter.validate_json(value)
        return adapter.validate_python(value)
    except ValidationError as e:
        err = e.errors()[0]
        msg = err["msg"].removeprefix("Value error, ")
        if err["type"] == "json_invalid":
            msg += " (lists and dicts are written as JSON: [64, 64], {\"key\": 1})"
        shown = value if isinstance(value, str) else json.dumps(value)
        raise UsageError(f"{_named(what, path)}={shown}: {msg}") from None


def overrides(items: Iterable[Assignment], tree: Tree, what: str = "--set") -> dict[str, Any]:
    """The nested dict the assignments set ({section: {field: value}}), each value
    validated by its field; later assignments win."""
    out: dict[str, Any] = {}
    for a in items:
        value = coerce(field_at(tree, a.path, what), a.value, a.path, a.typed, what)
        *parents, leaf = a.path.split(".")
        node = out
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    return out


def parse(
    items: Iterable[str] | None,
    tree: Tree,
    legacy: Legacy | None = None,
    on_deprecated: Callable[[str], None] | None = None,
    what: str = "--set",
) -> dict[str, Any]:
    """``overrides`` of the ``assignments`` of ``items``."""
    return overrides(assignments(items, tree, legacy, on_deprecated, what), tree, what)


def peek(items: Iterable[Assignment], path: str, field: FieldInfo, what: str = "--set") -> Any:
    """The value the last assignment to ``path`` sets (validated by ``field``), or None:
    for a setting that decides the rest of the tree (a model kind)."""
    found = None
    for a in items:
        if a.path == path:
            found = coerce(field, a.value, a.path, a.typed, what)
    return found


def merge(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    """``base`` updated by ``over``, nested dicts merged key by key."""
    out = dict(base)
    for k, v in over.items():
        out[k] = merge(out[k], v) if isinstance(v, Mapping) and isinstance(out.get(k), Mapping) else v
    return out


def flatten(tree: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """{"a": {"b": 1}} -> {"a.b": 1}: the paths ``--set`` takes."""
    out: dict[str, Any] = {}
    for k, v in tree.items():
        if isinstance(v, Mapping) and v:
            out.update(flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out
