"""ESTHER strategizer service."""
