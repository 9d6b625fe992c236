"""Table II and Fig. 3: the warehouse quadrotor (paper Sec. VI-C)."""
