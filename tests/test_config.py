import dataclasses
import unittest

from handover.config import ConfigError, load_config, require


@dataclasses.dataclass
class _Leaf:
    weight: float = 1.0

    def validate(self):
        require(self.weight >= 0, "weight", self.weight, ">= 0")


@dataclasses.dataclass
class _Root:
    leaf: _Leaf = dataclasses.field(default_factory=_Leaf)
    by_name: dict[str, _Leaf] = dataclasses.field(default_factory=dict)
    items: list[_Leaf] = dataclasses.field(default_factory=list)


class TestConfig(unittest.TestCase):
    def test_errors_name_the_path(self):
        with self.assertRaisesRegex(ConfigError, r"^leaf\.weight = -1\.0"):
            load_config(_Root, data="leaf: {weight: -1.0}\n")
        with self.assertRaisesRegex(ConfigError, r"^by_name\.REACH\.weight = -2\.0"):
            load_config(_Root, data="by_name: {REACH: {weight: -2.0}}\n")
        with self.assertRaisesRegex(ConfigError, r"^items\[1\]\.weight = -3\.0"):
            load_config(_Root, data="items: [{weight: 1.0}, {weight: -3.0}]\n")

    def test_valid_loads_and_needs_one_source(self):
        root = load_config(_Root, data="leaf: {weight: 2.0}\n")
        self.assertEqual(root.leaf.weight, 2.0)
        with self.assertRaises(ValueError):
            load_config(_Root)
        with self.assertRaises(FileNotFoundError):
            load_config(_Root, filename="/nonexistent.yaml")
