"""ESTHER base_driver service."""
