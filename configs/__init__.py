"""Configs, one Python file per use; each defines get_config(). See vrlpap_jax/config.py."""
