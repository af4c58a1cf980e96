"""Imagery in, prepared datasets out: importers, search areas, splits, game lists, synth data."""
