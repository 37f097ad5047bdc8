"""Compatibility with the official ST-P3 (OpenDriveLab/ST-P3): checkpoint import and tensor-name mapping."""
