"""Actors: plain classes (threshold server, ...) that the Ray factory wraps; the only package that may import ray."""
