"""Evaluation: metrics, running agents on the fixed game lists, tables, figures and the `airloc eval`/`airloc inspect` commands."""
