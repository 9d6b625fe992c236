"""Table I and Fig. 2: the highway with black ice (paper Sec. VI-B)."""
