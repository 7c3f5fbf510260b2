"""tdagger_dist: distributed robot-gated DAgger with timing-aware expert takeover (TimelyDAgger)."""
