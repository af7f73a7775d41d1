"""Alembic migrations of the study platform, shipped in the wheel as package data."""
