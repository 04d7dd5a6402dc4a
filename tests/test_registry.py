"""vpr.registry: unknown names and options fail with the valid ones."""

import pytest

from vpr import config
from vpr.errors import ConfigError
from vpr.features import get_extractor


def test_registry_errors():
    with pytest.raises(ConfigError, match=r"unknown features 'surf'; valid: \{rootsift"):
        get_extractor("surf")
    with pytest.raises(ConfigError, match="unknown preset"):
        config.resolve("huge")
    with pytest.raises(ConfigError, match="unknown configuration key 'vald'"):
        config.resolve("default", {"vald": {}})
