"""Typed configuration: dataclasses loaded from YAML, validated at load time.

Every configuration dataclass of the project may define `validate(self)`,
raising `ConfigError` through `require(...)`; `load_config` runs it after
Drake's `yaml_load_typed`, so bad input fails at load time with a message
that names the field, the value and what would be valid.
"""

import dataclasses
from pathlib import Path
from typing import Any, Callable, TypeVar

from pydrake.common.yaml import yaml_load_typed

T = TypeVar("T")


class ConfigError(ValueError):
    """A configuration value is invalid; the message names field and value."""

    def __init__(self, field: str, value: Any, expected: str):
        self.field = field
        self.value = value
        self.expected = expected
        super().__init__(f"{field} = {value!r} is invalid: expected {expected}")


def require(ok: bool, field: str, value: Any, expected: str) -> None:
    """Raises ConfigError(field, value, expected) unless `ok`."""
    if not ok:
        raise ConfigError(field, value, expected)


def validate_tree(obj: Any, prefix: str = "") -> None:
    """Calls `validate()` on a dataclass and, depth first, on its fields.

    A field's ConfigError is re-raised with the dotted path from the root,
    so `robot.mass` rather than `mass`.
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
            if prefix and not e.field.startswith(prefix):
                raise ConfigError(prefix + e.field, e.value, e.expected) from None
            raise


def load_config(schema: Callable[[], T], *, filename: str | Path | None = None,
                data: str | None = None, name: str | None = None,
                defaults: T | None = None) -> T:
    """Loads `schema` from YAML (a file or a string), then validates it.

    Args:
        schema: the dataclass type.
        filename: a YAML file; or
        data: YAML text.
        name: the top-level key to read (a scenario name); None for the root.
        defaults: values for fields the YAML omits.

    Raises:
        FileNotFoundError: `filename` does not exist.
        ConfigError: a value is invalid (see `validate_tree`).
    """
    if (filename is None) == (data is None):
        raise ValueError("load_config needs exactly one of filename= or data=")
    kwargs = dict(schema=schema, child_name=name)
    if defaults is not None:
        kwargs["defaults"] = defaults
    if filename is not None:
        if not Path(filename).is_file():
            raise FileNotFoundError(f"configuration file {str(filename)!r} not found")
        result = yaml_load_typed(filename=str(filename), **kwargs)
    else:
        result = yaml_load_typed(data=data, **kwargs)
    validate_tree(result)
    return result
