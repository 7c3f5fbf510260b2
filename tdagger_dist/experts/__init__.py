"""Experts as a scarce resource: the pool and allocator (``pool``), and the person's teleoperation page."""

from tdagger_dist.experts.pool import ALLOCATION_RULES, POOL_KINDS, ExpertPool

__all__ = ["ALLOCATION_RULES", "POOL_KINDS", "ExpertPool"]
