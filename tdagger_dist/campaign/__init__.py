"""Campaigns: the config tree, the multi-round driver (Algorithm 1 over the local or the Ray backend), its
scheduler and budgeted collection, and ``tdagger bench`` / ``tdagger verify``. No ray here: actors are handles."""
