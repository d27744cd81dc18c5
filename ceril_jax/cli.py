"""One command-line grammar for ceril_jax's entry points (`train`, `evaluate`, `table`,
`demo`, `events.show` and the scripts in `benchmarks/` and `experiments/`): `key=value` words (dotted keys
for nested options; a list as `a,b`, `[a,b]` or a single `a`), `--help` built from the
options' field docstrings, and one kind of error for a bad option: a line `error: ...`
naming it, exit status 2, before anything is built or compiled.

An entry point declares its options as a frozen dataclass with a docstring under each
field (CleanRL's and tyro's convention) whose `__post_init__` checks the values;
OmegaConf (already the config's parser) does the typing. A benchmark that times the
trainer also takes the trainer's own keys: `parse(..., rest=FIELD)` gathers the words
that are not its options into FIELD, for the trainer's parser to check.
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
    """A dataclass's field docstrings (the string literal under each field), its base
    classes' included (a subclass's own docstring wins)."""
    import ast
    import inspect
    import textwrap

    docs = {}
    for klass in reversed([k for k in cls.__mro__ if dataclasses.is_dataclass(k)]):
        body = ast.parse(textwrap.dedent(inspect.getsource(klass))).body[0].body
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
        shown = name if name.startswith("<") else f"{name}={show_value(default)}"  # `rest`: no default
        lines.append(f"  {shown}\n      {text or ''}")
    return "\n".join(lines)


def words(argv: list[str]) -> list[str]:
    """`argv` checked to be `key=value` words."""
    for word in argv:
        key, sep, _ = word.partition("=")
        if not sep or not key:
            raise ValueError(f"bad option {word!r}: give key=value words (see --help)")
    return argv


def dotlist(argv: list[str], schema) -> list[str]:
    """`key=value` words as OmegaConf reads them: a list option's `a,b` or single `a`
    becomes `[a,b]` or `[a]`."""
    out = []
    for word in words(argv):
        key, value = word.split("=", 1)
        if value[:1] not in "[(" and value != "null" and _is_sequence(schema, key):
            value = f"[{value}]"
        out.append(f"{key}={value}")
    return out


def _is_sequence(schema, key: str) -> bool:
    """Whether the option `key` holds a list (one whose default is null included)."""
    parent, _, last = key.rpartition(".")
    holder = OmegaConf.select(schema, parent, default=None) if parent else schema
    if not OmegaConf.is_dict(holder):
        return False
    try:
        node = holder._get_node(last)  # the node, not its value: a null list option is a list still
    except OmegaConfBaseException:  # an unknown key: the merge names it
        return False
    return OmegaConf.is_config(node) and not OmegaConf.is_dict(node)


def parse(cls: type[T], argv: list[str], rest: str | None = None) -> T:
    """`key=value` words -> an instance of the options dataclass `cls` (its field types
    checked, then its own `__post_init__`): a ValueError naming the bad key otherwise.
    With `rest`, the words whose key is none of the other fields go, as they are, into
    the field `rest` (a tuple of words, which `__post_init__` checks)."""
    words(argv)
    extra = ()
    if rest is not None:
        own = {f.name for f in dataclasses.fields(cls)} - {rest}
        extra = tuple(w for w in argv if w.split("=", 1)[0].split(".")[0] not in own)
        argv = [w for w in argv if w.split("=", 1)[0].split(".")[0] in own]
    schema = OmegaConf.structured(cls)
    dotted = dotlist(argv, schema)
    try:
        merged = OmegaConf.merge(schema, OmegaConf.from_dotlist(dotted))
    except OmegaConfBaseException as e:
        raise option_error(e, schema, dotted) from None
    values = OmegaConf.to_container(merged)
    if rest is not None:
        values[rest] = extra
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in values.items()})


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


def run(main: Callable[[T], int | None], cls: type[T], doc: str, argv: list[str], rest: str | None = None) -> int:
    """An entry point: `--help` prints `doc` and the keys (exit 0); a bad option, from the
    parser, the options' checks or a `UsageError` of `main`, prints one line (exit 2);
    anything else keeps its traceback. Returns `main`'s exit status (None: 0). `rest`:
    see `parse`; its field is listed as the words it takes."""
    if any(a in ("-h", "--help") for a in argv):
        rows = [(f"<{k}>" if k == rest else k, d, t) for k, d, t in keys(cls)]
        print(help_text(doc, rows))
        return 0
    try:
        options = parse(cls, argv, rest)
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


def check_int(key: str, value, minimum: int) -> int:
    """An integer option >= `minimum` (a bool is not one), as an int."""
    check(
        isinstance(value, int) and not isinstance(value, bool) and value >= minimum,
        key,
        value,
        f"integers >= {minimum}",
    )
    return int(value)
