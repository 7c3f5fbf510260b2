"""Campaigns: the multi-round driver (Algorithm 1), its config tree, scheduler and budgeted collection, the bench.

The driver talks to actor handles of either backend (``local`` in-process, ``ray``); no ray here.
"""
