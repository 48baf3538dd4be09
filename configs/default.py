"""The embedded default: the built-in Jackal camera at full resolution, paper-sized patches."""

from configs.base import Config


def get_config() -> Config:
    return Config()
