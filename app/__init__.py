"""The human-baseline study platform (FastAPI + Jinja2) and the `airloc` command."""
