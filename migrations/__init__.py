"""Alembic migrations of the registry catalog (the only thing that creates or changes its schema)."""
