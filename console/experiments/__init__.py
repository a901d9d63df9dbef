"""Headless experiments: TOML files, the runner, the report."""
