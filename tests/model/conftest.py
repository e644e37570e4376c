import pytest

from palm.config import PALMConfig
from palm.testing import micro_config


@pytest.fixture
def micro_cfg() -> PALMConfig:
    return micro_config()
