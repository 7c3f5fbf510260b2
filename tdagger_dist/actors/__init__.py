"""Actors: plain classes (threshold server, ...) that a backend spawns; the only package that may import ray."""
