"""One command-line grammar for ceril_jax's entry points (`train`, `evaluate`, `table`,
`demo`, `events.show`): `key=value` words (dotted keys for nested options), `--help`
built from the options' field docstrings, and one kind of error for a bad option: a
line `error: ...` naming it, exit status 2, before anything is built or compiled.

An entry point declares its options as a frozen dataclass with a docstring under each
field (CleanRL's and tyro's convention) whose `__post_init__` checks the values;
OmegaConf (already the config's parser) does the typing.
"""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Callable, Iterable
from typing import Any, TypeVar

from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException

# The exit status of a bad option (argparse's and click's).
USAGE = 2

T = TypeVar("T")


class UsageError(ValueError):
    """A bad option found after parsing (a run folder that cannot be used as asked, ...)."""


def show_value(value) -> str:
    """A default as it is typed on the command line."""
    if value is None or isinstance(value, bool):
        return "null" if value is None else str(value).lower()
    if isinstance(value, (tuple, list)):
        return "[" + ",".join(show_value(v) for v in value) + "]"
    if isinstance(value, float):
        return f"{value:g}"
    return '""' if value == "" else str(value)


def field_docs(cls) -> dict[str, str]:
    """A dataclass's field docstrings (the string literal under each field)."""
    import ast
    import inspect
    import textwrap

    body = ast.parse(textwrap.dedent(inspect.getsource(cls))).body[0].body
    docs = {}
    for node, after in zip(body, body[1:]):
        is_doc = isinstance(after, ast.Expr) and isinstance(after.value, ast.Constant)
        if isinstance(node, ast.AnnAssign) and is_doc and isinstance(after.value.value, str):
            docs[node.target.id] = " ".join(after.value.value.split())
    return docs


def keys(cls, prefix: str = "") -> list[tuple[str, Any, str | None]]:
    """Every key of an options dataclass: (name as typed, e.g. `net.channels`; default;
    docstring), nested dataclasses flattened."""
    docs, rows = field_docs(cls), []
    for f in dataclasses.fields(cls):
        default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
        if dataclasses.is_dataclass(default):
            rows += keys(type(default), f"{prefix}{f.name}.")
        else:
            rows.append((prefix + f.name, default, docs.get(f.name)))
    return rows


def help_text(doc: str, rows: Iterable[tuple[str, Any, str | None]], heading: str = "keys (key=value):") -> str:
    lines = [doc.strip(), "", heading]
    for name, default, text in rows:
        lines.append(f"  {name}={show_value(default)}\n      {text or ''}")
    return "\n".join(lines)


def words(argv: list[str]) -> list[str]:
    """`argv` checked to be `key=value` words."""
    for word in argv:
        key, sep, _ = word.partition("=")
        if not sep or not key:
            raise ValueError(f"bad option {word!r}: give key=value words (see --help)")
    return argv


def parse(cls: type[T], argv: list[str]) -> T:
    """`key=value` words -> an instance of the options dataclass `cls` (its field types
    checked, then its own `__post_init__`): a ValueError naming the bad key otherwise."""
    schema = OmegaConf.structured(cls)
    dotlist = words(argv)
    try:
        merged = OmegaConf.merge(schema, OmegaConf.from_dotlist(dotlist))
    except OmegaConfBaseException as e:
        raise option_error(e, schema, dotlist) from None
    return cls(**OmegaConf.to_container(merged))


def option_error(error: OmegaConfBaseException, schema, dotlist: list[str]) -> ValueError:
    """OmegaConf's `error` merging the `key=value` words `dotlist` into `schema`, as one
    line naming the key and the keys allowed beside it. OmegaConf names no key for a
    list's bad element: the word is then found by merging each alone."""
    key = getattr(error, "full_key", None) or ""
    reason = str(error).splitlines()[0]
    if not key or "$VALUE" in reason:
        key, reason = _offending(schema, dotlist)
    return ValueError(f"bad option {key!r}: {reason}. Allowed keys: {_allowed_keys(schema, key)}")


def _offending(schema, dotlist: list[str]) -> tuple[str, str]:
    """The first `key=value` of `dotlist` that the schema refuses on its own, and why."""
    for word in dotlist:
        try:
            OmegaConf.merge(schema, OmegaConf.from_dotlist([word]))
        except OmegaConfBaseException:
            key, value = word.split("=", 1)
            node = OmegaConf.select(schema, key, default=None)
            default = OmegaConf.to_container(node) if OmegaConf.is_config(node) else node
            return key, f"{value!r} is not of the kind of its default, {show_value(default)}"
    return "", "the values do not fit together"


def _allowed_keys(schema, key: str) -> list[str]:
    """The keys beside `key` (its parent's; the top level's for an unknown parent)."""
    parent = key.rsplit(".", 1)[0] if "." in key else ""
    node = OmegaConf.select(schema, parent) if parent else schema
    if node is None or not OmegaConf.is_config(node):
        node = schema
    return sorted(f"{parent}.{k}" if parent else k for k in node.keys())


def run(main: Callable[[T], int | None], cls: type[T], doc: str, argv: list[str]) -> int:
    """An entry point: `--help` prints `doc` and the keys (exit 0); a bad option, from the
    parser, the options' checks or a `UsageError` of `main`, prints one line (exit 2);
    anything else keeps its traceback. Returns `main`'s exit status (None: 0)."""
    if any(a in ("-h", "--help") for a in argv):
        print(help_text(doc, keys(cls)))
        return 0
    try:
        options = parse(cls, argv)
    except ValueError as e:
        return usage_error(e)
    try:
        return main(options) or 0
    except UsageError as e:
        return usage_error(e)


def usage_error(error: Exception) -> int:
    print(f"error: {error}", file=sys.stderr)
    return USAGE


def check(cond: bool, key: str, value, allowed: str) -> None:
    """A named error for an option's value."""
    if not cond:
        raise ValueError(f"{key}={value!r} is invalid: allowed values are {allowed}")
