"""ESTHER sim service."""
