"""Campaigns: the in-process reference of Algorithm 1 (the Ray multi-round driver builds on it). No ray here."""
