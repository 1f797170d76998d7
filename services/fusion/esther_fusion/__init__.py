"""ESTHER fusion service."""
