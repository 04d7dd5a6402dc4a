"""vpr.registry: unknown names and options fail with the valid ones."""

import pytest

from vpr import config
from vpr.errors import ConfigError
from vpr.features import get_extractor
from vpr.registry import Registry, merge_conf


def test_registry_errors():
    with pytest.raises(ConfigError, match=r"unknown features 'surf'; valid: \{rootsift"):
        get_extractor("surf")
    with pytest.raises(ConfigError, match="unknown preset"):
        config.resolve("huge")
    with pytest.raises(ConfigError, match="unknown configuration key 'vald'"):
        config.resolve("default", {"vald": {}})


def test_a_registry_lists_its_names_and_imports_an_entry_on_first_use():
    reg = Registry("widget", {"a": 1, "lazy": "vpr.geo:haversine_m"}, aliases={"b": "a"})
    assert reg.names() == ("a", "lazy", "b") and "b" in reg and "c" not in reg and list(reg) == ["a", "lazy"]
    assert reg.get("b") == 1
    from vpr import geo

    assert reg.get("lazy") is geo.haversine_m
    with pytest.raises(ConfigError, match=r"^unknown widget 'c'; valid: \{a,lazy,b\}$"):
        reg.get("c")


def test_merge_conf_keeps_the_defaults_and_refuses_unknown_options():
    conf = merge_conf({"x": 1, "y": 2}, {"y": 3}, "widget")
    assert (conf.x, conf.y) == (1, 3)
    with pytest.raises(ConfigError, match=r"^unknown widget options \['z'\]; valid: \['x', 'y'\]$"):
        merge_conf({"x": 1, "y": 2}, {"z": 0}, "widget")


def test_every_registry_of_the_project_fails_the_same_way():
    from vpr.backends import BACKENDS
    from vpr.datasets import READERS
    from vpr.parallel import ENGINES
    from vpr.verify import MATCHERS

    for reg, what in ((BACKENDS, "search backend"), (READERS, "dataset format"), (ENGINES, "engine")):
        with pytest.raises(ConfigError, match=rf"^unknown {what} 'nope'; valid: \{{"):
            reg.get("nope")
    with pytest.raises(ConfigError, match="unknown matching mode 'nope'"):
        MATCHERS.get("nope")
    assert READERS.get("utm-names") is READERS.get("benchmark")
