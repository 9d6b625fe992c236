"""Fig. 1: safe sets of the double integrator against the HJ viability kernel, and library coverage."""
