"""Read config files (YAML, TOML or JSON) into pydantic models with one-line errors."""

from __future__ import annotations

import json
import os
import stat
import sys
from pathlib import Path
from typing import TypeVar

import yaml
from pydantic import BaseModel, ValidationError

from lssm_cli.errors import ConfigError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

M = TypeVar("M", bound=BaseModel)

SUFFIXES = {".yaml": "yaml", ".yml": "yaml", ".toml": "toml", ".json": "json"}

MAX_CONFIG_BYTES = 1 << 20
"""Config files larger than this (1 MiB) are refused before they are read."""


def read_text(path: Path, max_bytes: int = MAX_CONFIG_BYTES, what: str = "config file") -> str:
    """The UTF-8 text of the regular file ``path`` (not a FIFO, device or directory) of at
    most ``max_bytes``; anything else is a ConfigError naming the file (and ``what`` it
    should have been)."""
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))  # a FIFO must not block the open
    except OSError as e:
        raise ConfigError(f"{path}: cannot read {what}: {e.strerror or e}") from None
    st = os.fstat(fd)
    if not stat.S_ISREG(st.st_mode):
        os.close(fd)
        raise ConfigError(f"{path}: not a regular file, so not a {what}")
    with os.fdopen(fd, "rb") as f:
        if st.st_size > max_bytes:
            raise ConfigError(f"{path}: {st.st_size:,} bytes, larger than a {what} can be ({max_bytes:,})")
        try:
            raw = f.read(max_bytes + 1)
        except OSError as e:
            raise ConfigError(f"{path}: cannot read {what}: {e.strerror or e}") from None
    if len(raw) > max_bytes:  # grew while being read
        raise ConfigError(f"{path}: larger than a {what} can be ({max_bytes:,} bytes)")
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise ConfigError(f"{path}: not a text file (not UTF-8 at byte {e.start}), so not a {what}") from None


def read_mapping(path: str | Path) -> dict:
    """Parse a YAML, TOML or JSON file (chosen by suffix) into a dict."""
    path = Path(path)
    kind = SUFFIXES.get(path.suffix.lower())
    if kind is None:
        raise ConfigError(
            f"{path}: unknown config format {path.suffix!r} (use .yaml, .yml, .toml or .json)"
        )
    text = read_text(path)
    try:
        if kind == "yaml":
            data = yaml.safe_load(text)
        elif kind == "toml":
            data = tomllib.loads(text)
        else:
            data = json.loads(text)
    except (yaml.YAMLError, tomllib.TOMLDecodeError, json.JSONDecodeError) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ConfigError(f"{path}: not valid {kind.upper()}: {first}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level")
    return data


def format_validation_error(err: ValidationError) -> str:
    """The first validation problem as 'location: message' on one line."""
    e = err.errors()[0]
    loc = ".".join(str(p) for p in e["loc"])
    msg = e["msg"].removeprefix("Value error, ")
    more = f" (and {len(err.errors()) - 1} more)" if len(err.errors()) > 1 else ""
    return f"{loc}: {msg}{more}" if loc else f"{msg}{more}"


def load_model(model: type[M], path: str | Path, ignore: tuple[str, ...] = ()) -> M:
    """Validate the file at ``path`` as ``model``, its top-level keys in ``ignore`` left
    out (sections other readers own); errors name the file."""
    data = {k: v for k, v in read_mapping(path).items() if k not in ignore}
    try:
        return model.model_validate(data)
    except ValidationError as e:
        raise ConfigError(f"{path}: {format_validation_error(e)}") from None
