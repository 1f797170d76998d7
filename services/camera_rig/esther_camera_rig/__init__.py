"""ESTHER camera_rig service."""
