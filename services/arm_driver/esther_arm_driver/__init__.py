"""ESTHER arm_driver service."""
