"""Fixtures and test doubles shared by several test folders, loaded as pytest plugins by tests/conftest.py."""
