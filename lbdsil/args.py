"""Command-line flags generated from the config dataclasses: a field has one home.

`add_config_args(parser, Config)` adds one flag per field of a (nested) frozen config dataclass; the
field's docstring (the string literal under it) becomes the help, its default the default.
`config_from_args(Config, ns)` builds the dataclass back from the parsed flags, on top of an
optional `--config FILE` (JSON or TOML of the same fields, unknown keys refused), through the
strict `world_model.scenario.build_dataclass`, then `validate()`s it. Child processes (the
launcher's world and runtimes) get a config file, not a command line assembled by hand.

Flag names: `--` + the field name with its unit suffix dropped (`latency_s` -> `--latency`,
`gps_noise_m` -> `--gps-noise`), dashes for underscores, unless the field's metadata names one
(`field(metadata={"flag": "--failsafe"})`). Nested dataclasses are flattened (their fields get
flags of their own; two fields with one flag are an error when the parser is built). Types:
bool (store_true; `--no-X` when the default is true), int, float, str, `X | None`, `tuple[str, ...]`
(repeatable; a comma list with `metadata={"csv": True}`),
`tuple[int, ...]` (comma list) and `tuple[tuple[str, float], ...]` (repeatable
NAME=VALUE). `metadata={"type": f}` parses a value with f (an argparse type), `metadata={"choices":
(...)}` restricts it; `metadata={"const": V}` lets the flag
stand alone for V (its value optional); `metadata={"aliases": ("--old",)}` adds other names.

`metadata={"positional": True}` makes a `str` or `tuple[str, ...]` field a positional argument, in
field order: a str without a default is one required value, with a default an optional one; a
tuple takes any number of values (at least one without a default). Its name in usage and errors is
`metadata["metavar"]`, else the field name in capitals (`{a,b}` for a field with choices); choices
are checked by its argparse type. A positional that is absent stays unset, so a `--config` file's
value stands.

A nested config that is a template of a child's config (the launcher's world and runtimes) names in
its field's metadata what the parent sets itself (`"parent_sets": ("link", "log", ...)`, dotted
paths inside it: no flag) and which of its flags it renames (`"flags": {"runtime.seed":
"--runtime-seed"}`). Its default instance is the base its flags change: the parsed config keeps
what the template sets and the flags do not.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import functools
import inspect
import json
import re
import textwrap
import tomllib
import types
import typing
from pathlib import Path
from typing import Any

from wire.addresses import parse_int_list
from world_model.scenario import build_dataclass

_UNITS = {"_mps2": "M/S2", "_mps": "M/S", "_hz": "HZ", "_s": "SECONDS", "_m": "METRES", "_j": "JOULES", "_w": "WATTS"}


@functools.cache
def field_docs(cls: type) -> dict[str, str]:
    """Field name -> the docstring written under it in the class body."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass):
            continue
        try:
            tree = ast.parse(textwrap.dedent(inspect.getsource(klass)))
        except (OSError, TypeError):
            continue
        body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
        for node, nxt in zip(body, body[1:] + [None], strict=True):
            if (
                isinstance(node, ast.AnnAssign)
                and isinstance(node.target, ast.Name)
                and isinstance(nxt, ast.Expr)
                and isinstance(nxt.value, ast.Constant)
                and isinstance(nxt.value.value, str)
            ):
                docs[node.target.id] = " ".join(nxt.value.value.split())
    return docs


def flag_name(f: dataclasses.Field) -> str:
    """`--name` of a field's flag (a positional: its name in usage, e.g. SESSION_DIR)."""
    if f.metadata.get("positional"):
        return f.metadata.get("metavar", f.name.upper())
    if "flag" in f.metadata:
        return f.metadata["flag"]
    name = f.name
    for unit in _UNITS:
        if name.endswith(unit) and len(name) > len(unit):
            name = name[: -len(unit)]
            break
    return "--" + name.replace("_", "-")


def int_list(text: str) -> list[int]:
    """argparse type of a comma list of integers (wire.addresses.parse_int_list)."""
    try:
        return parse_int_list(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _str_list(text: str) -> list[str]:
    return [v.strip() for v in text.split(",") if v.strip()]


def _name_value(text: str) -> list:
    name, sep, value = text.partition("=")
    try:
        if not sep:
            raise ValueError
        return [name.strip().upper(), float(value)]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE, e.g. GLOBAL_POSITION_INT=5, got {text!r}") from None


def _optional(tp: Any) -> Any:
    """X for `X | None`, else None."""
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1:
            return args[0]
    return None


def _walk(cls: type, path: tuple[str, ...] = (), defaults: Any = None, flags: dict | None = None):
    """(field, type, owner class, dotted path, default, flag) of every leaf field of a nested config
    dataclass that gets a flag; defaults come from the enclosing field's default instance when there
    is one, flag renames from the metadata of the fields above (`flags`: dotted path -> flag)."""
    hints = typing.get_type_hints(cls)
    flags = flags or {}
    for f in dataclasses.fields(cls):
        if f.name.startswith("_") or f.metadata.get("cli") is False:
            continue
        tp = hints[f.name]
        here = path + (f.name,)
        default = _default(f) if defaults is None else getattr(defaults, f.name)
        if dataclasses.is_dataclass(tp) and not f.metadata.get("flag"):
            inner = dict(flags)
            inner.update({".".join(here) + "." + k: v for k, v in f.metadata.get("flags", {}).items()})
            skipped = tuple(".".join(here) + "." + k for k in f.metadata.get("parent_sets", ()))
            for leaf in _walk(tp, here, None if default is dataclasses.MISSING else default, inner):
                dotted = ".".join(leaf[3])
                if not any(dotted == s or dotted.startswith(s + ".") for s in skipped):
                    yield leaf
        else:
            yield f, tp, cls, here, default, flags.get(".".join(here), flag_name(f))


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return dataclasses.MISSING


def add_config_args(parser: argparse.ArgumentParser, cls: type, config_file: bool = True) -> None:
    """One flag (or positional) per field of `cls` (see the module docstring); `config_file`: a
    `--config FILE` of its fields too."""
    if config_file:
        parser.add_argument(
            "--config",
            metavar="FILE",
            default=argparse.SUPPRESS,
            help=f"a JSON or TOML file of {cls.__name__} fields; flags given as well override it",
        )
    seen: dict[str, str] = {}
    for f, tp, owner, path, default, flag in _walk(cls):
        dotted = ".".join(path)
        if flag in seen:
            raise ValueError(f"{cls.__name__}: fields {seen[flag]} and {dotted} both want the flag {flag}")
        seen[flag] = dotted
        doc = field_docs(owner).get(f.name, "")
        if f.metadata.get("positional"):
            parser.add_argument("cfg:" + dotted, **_positional(f, tp, default, dotted, flag, doc))
            continue
        kw: dict[str, Any] = {"dest": "cfg:" + dotted, "default": argparse.SUPPRESS}
        inner = _optional(tp)
        if tp is bool:
            if default is True:
                kw["action"] = argparse.BooleanOptionalAction
            else:
                kw["action"] = "store_true"
        elif typing.get_origin(tp) is tuple:
            args = typing.get_args(tp)
            if args == (str, Ellipsis) and f.metadata.get("csv"):
                kw.update(type=_str_list, metavar=f.metadata.get("metavar", "A,B,..."))
            elif args == (str, Ellipsis):
                kw.update(action="append", metavar=f.metadata.get("metavar", "VALUE"))
            elif args == (int, Ellipsis):
                kw.update(type=int_list, metavar=f.metadata.get("metavar", "N,N,..."))
            elif args == (tuple[str, float], Ellipsis):
                kw.update(action="append", type=_name_value, metavar=f.metadata.get("metavar", "NAME=VALUE"))
            else:
                raise TypeError(f"{dotted}: no flag for type {tp!r}")
        elif tp in (int, float, str) or inner in (int, float, str):
            unit = next((label for suffix, label in _UNITS.items() if f.name.endswith(suffix)), None)
            fallback = unit or {int: "N", float: "X", str: "TEXT"}[inner or tp]
            kw.update(type=inner or tp, metavar=f.metadata.get("metavar", fallback))
        else:
            raise TypeError(f"{dotted}: no flag for type {tp!r}")
        if "type" in f.metadata:  # a stricter parse of the value (positive integers, known names)
            kw["type"] = f.metadata["type"]
        if "choices" in f.metadata:
            kw["choices"] = f.metadata["choices"]
        if "const" in f.metadata:  # the flag alone means this value (`--view` = the default address)
            kw.update(nargs="?", const=f.metadata["const"])
        shown = (
            "" if default is dataclasses.MISSING or default in ("", (), None) or tp is bool else f" (default: {_shown(default)})"
        )
        required = default is dataclasses.MISSING
        kw["help"] = (doc + shown + (" (required)" if required else "")).replace("%", "%%")
        parser.add_argument(flag, *f.metadata.get("aliases", ()), **kw)


def _shown(default: Any) -> str:
    """A default as the flag takes it: a tuple of values as a comma list."""
    if isinstance(default, tuple) and all(isinstance(v, (int, float, str)) for v in default):
        return ",".join(map(str, default))
    return str(default)


def _positional(f: dataclasses.Field, tp: Any, default: Any, dotted: str, name: str, doc: str) -> dict:
    """argparse keywords of a positional field (see the module docstring)."""
    many = typing.get_origin(tp) is tuple
    if not (tp is str or (many and typing.get_args(tp) == (str, Ellipsis))):
        raise TypeError(f"{dotted}: a positional is a str or tuple[str, ...], not {tp!r}")
    required = default is dataclasses.MISSING
    choices = f.metadata.get("choices")
    base = f.metadata.get("type", str)

    def parse(text: str) -> Any:
        if text is argparse.SUPPRESS:  # argparse passes an absent optional positional's default through its type
            return text
        value = base(text)
        if choices is not None and value not in choices:
            raise argparse.ArgumentTypeError(f"invalid choice: {text!r} (choose from {', '.join(choices)})")
        return value

    shown = "" if required or default in ("", ()) else f" (default: {_shown(default)})"
    return {
        "metavar": "{" + ",".join(choices) + "}" if choices and "metavar" not in f.metadata else name,
        "nargs": ("+" if required else "*") if many else (None if required else "?"),
        "type": parse,
        "default": argparse.SUPPRESS,
        "help": (doc + shown).replace("%", "%%"),
    }


def read_config_file(path: str) -> dict:
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise ValueError(f"--config {path}: cannot read it ({exc.strerror})") from None
    try:
        data = tomllib.loads(text) if p.suffix == ".toml" else json.loads(text)
    except (ValueError, tomllib.TOMLDecodeError) as exc:
        raise ValueError(f"--config {path}: not valid {'TOML' if p.suffix == '.toml' else 'JSON'} ({exc})") from None
    if not isinstance(data, dict):
        raise ValueError(f"--config {path}: expected a table of config fields")
    return data


def config_from_args(cls: type, ns: argparse.Namespace, **fixed: Any):
    """The config `cls` from `--config` (if given), the flags given, then `fixed` (dotted path ->
    value, what the command sets itself); validated."""
    data = read_config_file(ns.config) if getattr(ns, "config", None) else {}
    given = {k[4:]: v for k, v in vars(ns).items() if k.startswith("cfg:")}
    for dotted, value in (given | fixed).items():
        node = data
        *parents, leaf = dotted.split(".")
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = list(value) if isinstance(value, tuple) else value
    data = _on_templates(cls, data)
    missing = [
        flag
        for f, _, _, path, default, flag in _walk(cls)
        if len(path) == 1 and default is dataclasses.MISSING and f.name not in data
    ]
    if missing:
        raise ValueError(f"{', '.join(missing)} is required")
    cfg = build_dataclass(cls, data)
    if not hasattr(cfg, "validate"):
        return cfg
    try:
        return cfg.validate()
    except ValueError as exc:  # "latency_s = -1.0: ..." -> "--latency: latency_s = -1.0: ..."
        field = re.match(r"([\w.]+) = ", str(exc))
        flags = {p[-1]: flag for _, _, _, p, _, flag in _walk(cls)}
        flags |= {".".join(p): flag for _, _, _, p, _, flag in _walk(cls)}
        name = field.group(1) if field else ""
        flag = flags.get(name) or flags.get(name.split(".")[-1])
        if flag:
            raise ValueError(f"{flag}: {exc}") from None
        raise


def _on_templates(cls: type, data: dict) -> dict:
    """`data` over the default instances of `cls`'s nested configs where they differ from their
    class's defaults (a template: the launcher's world waits longer than a world's defaults)."""
    hints = typing.get_type_hints(cls)
    out = dict(data)
    for f in dataclasses.fields(cls):
        tp, default = hints[f.name], _default(f)
        if not dataclasses.is_dataclass(tp) or default is dataclasses.MISSING:
            continue
        given = out.get(f.name, {})
        if not isinstance(given, dict):
            continue  # build_dataclass says what is wrong with it
        try:
            plain = default == tp()
        except TypeError:  # required fields: the default instance is the only base
            plain = False
        base = {} if plain else _plain(default)
        out[f.name] = _merge(base, _on_templates(tp, given))
    return out


def _plain(cfg: Any) -> dict:
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


def _merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out
