"""Thin HTTP handlers: participant pages, the game API, images, page events."""
