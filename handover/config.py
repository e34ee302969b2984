"""Typed configuration: dataclasses loaded from YAML, validated at load time.

Every configuration dataclass of the project may define `validate(self)`,
raising `ConfigError` through `require(...)`; `load_config` runs it after
Drake's `yaml_load_typed`, so bad input fails at load time with a message
that names the field, the value and what would be valid.

Every error of input a user can fix is an `InputError`: a missing file, YAML
syntax (with line and column), an unknown key or a wrong type (with the
field's dotted path), an invalid value (`ConfigError`), an unknown scenario.
The command line prints such an error as one line and exits with status 2
(`handover.__main__`); any other exception is a bug and keeps its traceback.
"""

import dataclasses
import types
import typing
from pathlib import Path
from typing import Any, Callable, TypeVar

import numpy as np
import yaml
from pydrake.common.yaml import yaml_load, yaml_load_typed

T = TypeVar("T")


class InputError(Exception):
    """Input the user can fix. `source` names where it came from (a file, a
    scenario in it, a flag), or is None; `str()` is the message alone."""

    source: str | None = None

    def with_source(self, source: str | None) -> "InputError":
        """Sets `source` unless it is already set; returns self."""
        if self.source is None:
            self.source = source
        return self

    def one_line(self) -> str:
        """The message on one line, prefixed by its source."""
        text = " ".join(str(self).split())
        return f"{self.source}: {text}" if self.source else text


class ConfigError(InputError, ValueError):
    """A configuration value is invalid; the message names field and value."""

    def __init__(self, field: str, value: Any, expected: str):
        self.field = field
        self.value = value
        self.expected = expected
        super().__init__(f"{field} = {value!r} is invalid: expected {expected}")


class ConfigFileError(InputError, FileNotFoundError):
    """A configuration file is missing, or it or a name in it cannot be read
    (YAML syntax, an unknown key, a wrong type, an unknown scenario)."""


def require(ok: bool, field: str, value: Any, expected: str) -> None:
    """Raises ConfigError(field, value, expected) unless `ok`."""
    if not ok:
        raise ConfigError(field, value, expected)


def validate_tree(obj: Any, prefix: str = "") -> None:
    """Calls `validate()` on a dataclass and, depth first, on its fields.

    Each `validate()` checks its own node (its fields and the relations
    between its children, which it may assume valid); this walk checks a
    tree, every node once. Trees are checked where they enter: at load
    (`load_config`), and by the builder or system that a script hands a
    config to. A field's ConfigError is re-raised with the dotted path from
    the root, so `robot.mass` rather than `mass`.
    """
    if not dataclasses.is_dataclass(obj):
        return
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if isinstance(value, dict):
            items = [(f"{f.name}.{k}", v) for k, v in value.items()]
        elif isinstance(value, (list, tuple)):
            items = [(f"{f.name}[{i}]", v) for i, v in enumerate(value)]
        else:
            items = [(f.name, value)]
        for name, item in items:
            validate_tree(item, f"{prefix}{name}.")
    validate = getattr(obj, "validate", None)
    if callable(validate):
        try:
            validate()
        except ConfigError as e:
            if prefix and e.source is None and not e.field.startswith(prefix):
                raise ConfigError(prefix + e.field, e.value, e.expected) from None
            raise


def load_config(schema: Callable[[], T], *, filename: str | Path | None = None,
                data: str | None = None, name: str | None = None,
                defaults: T | None = None, source: str | None = None) -> T:
    """Loads `schema` from YAML (a file or a string), then validates it.

    Args:
        schema: the dataclass type.
        filename: a YAML file; or
        data: YAML text.
        name: the top-level key to read (a scenario name); None for the root.
        defaults: values for fields the YAML omits.

        source: where the YAML came from, for messages (default: the file's
            name, or "YAML text"), e.g. "--scenario_text".

    Raises:
        ConfigFileError (a FileNotFoundError): `filename` does not exist; the
            YAML has a syntax error (line and column), an unknown key or a
            value of the wrong type (its dotted path); `name` is not in it
            (the names that are).
        ConfigError: a value is invalid (see `validate_tree`).
    Both have `source` set to the file (and `name`) or `source`.
    """
    if (filename is None) == (data is None):
        raise ValueError("load_config needs exactly one of filename= or data=")
    where = source or (str(filename) if filename is not None else "YAML text")
    if name is not None:
        where += f", {name!r}"
    kwargs = dict(schema=schema, child_name=name)
    if defaults is not None:
        kwargs["defaults"] = defaults
    try:
        if filename is not None:
            if not Path(filename).is_file():
                raise ConfigFileError("no such file").with_source(str(filename))
            text = Path(filename).read_text()
        else:
            text = data
        document = parse_yaml(text)
        if name is not None:
            if not isinstance(document, dict) or name not in document:
                names = [k for k in document if not str(k).startswith("_")] \
                    if isinstance(document, dict) else []
                raise ConfigFileError(f"no scenario or entry {name!r}; it has {names}"
                                      ).with_source(source or str(filename or "YAML text"))
        try:
            result = yaml_load_typed(data=text, **kwargs)
        except (RuntimeError, ValueError, TypeError, KeyError) as e:
            node = document[name] if name is not None else document
            found = diagnose(node, schema)
            raise ConfigFileError(found or f"does not fit {schema.__name__}: "
                                  f"{type(e).__name__}: {e}") from e
        validate_tree(result)
    except InputError as e:
        raise e.with_source(where)
    return result


def parse_yaml(text: str):
    """The YAML document (PyYAML, as Drake's loader); ConfigFileError with the
    line and column of a syntax error."""
    try:
        return yaml_load(data=text)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark else ""
        problem = getattr(e, "problem", None) or str(e)
        context, begun = getattr(e, "context", None), getattr(e, "context_mark", None)
        if context and begun:
            problem += f" ({context} at line {begun.line + 1}, column {begun.column + 1})"
        raise ConfigFileError(f"YAML syntax error at {where}{problem}") from None


def _unwrap_optional(hint):
    """(X, True) for Optional[X] / X | None, else (hint, False)."""
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if len(args) == 1 and len(args) < len(typing.get_args(hint)):
            return args[0], True
    return hint, False


def diagnose(node: Any, schema: Any, path: str = "") -> str | None:
    """Why YAML `node` does not load as `schema`: the first unknown key or
    value of the wrong type, with its dotted path; None if none is found.

    Drake's loader says only "The fields ['x'] were unknown to the schema" or
    "could not convert string to float: 'three'"; this names the field. It
    only explains an error Drake's loader raised, so it may be partial: a
    schema it cannot read (a variant, a pybind class) returns None.
    """
    hint, optional = _unwrap_optional(schema)
    here = path or "the root"
    if node is None:
        return None if optional or path == "" else f"{here} = null is invalid: expected a value"
    if dataclasses.is_dataclass(hint):
        if not isinstance(node, dict):
            return f"{here} = {node!r} is invalid: expected a mapping of {hint.__name__}'s fields"
        hints = typing.get_type_hints(hint)
        names = [f.name for f in dataclasses.fields(hint)]
        for key, value in node.items():
            if key not in names:
                return (f"{path + '.' if path else ''}{key}: unknown key in {hint.__name__}; "
                        f"valid keys: {names}")
            found = diagnose(value, hints[key], f"{path + '.' if path else ''}{key}")
            if found:
                return found
        return None
    origin = typing.get_origin(hint)
    if origin in (list, tuple) or hint is np.ndarray:
        if not isinstance(node, list):
            return f"{here} = {node!r} is invalid: expected a list"
        args = typing.get_args(hint)
        for i, item in enumerate(node):
            found = diagnose(item, args[0] if args else float, f"{path}[{i}]")
            if found:
                return found
        return None
    if origin is dict:
        if not isinstance(node, dict):
            return f"{here} = {node!r} is invalid: expected a mapping"
        value_hint = typing.get_args(hint)[1] if typing.get_args(hint) else Any
        for key, value in node.items():
            found = diagnose(value, value_hint, f"{path}.{key}")
            if found:
                return found
        return None
    expected = {float: ("a number", (int, float)), int: ("an integer", (int,)),
                bool: ("true or false", (bool,)), str: ("a string", (str,))}.get(hint)
    if expected is not None:
        what, kinds = expected
        if not isinstance(node, kinds) or (hint is not bool and isinstance(node, bool)):
            return f"{here} = {node!r} is invalid: expected {what}"
    return None
