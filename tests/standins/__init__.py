"""Tiny stand-in models for tests only (never used to report results)."""
