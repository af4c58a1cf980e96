"""Alembic's script folder for the study database: env.py, script.py.mako and versions/ (one
revision per schema version, v1, v2, ...). app/schema.py runs them; see its docstring."""
