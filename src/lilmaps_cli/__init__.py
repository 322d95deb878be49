"""lilmaps: incremental implicit language maps (LiLMaps, WACV 2025)."""

__version__ = "0.1.0"
