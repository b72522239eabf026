"""Configuration profiles (YAML beside this file) and the typed config object they load into."""
from conf.config import Config, ConfigError, DATASET_NAMES, PROFILES, config_from_argv, help_text, load_config

__all__ = ["Config", "ConfigError", "DATASET_NAMES", "PROFILES", "config_from_argv", "help_text", "load_config"]
