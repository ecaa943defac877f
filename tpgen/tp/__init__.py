"""TP model transformation: sampling, HOSVD, convex hulls (a library for any LPV model)."""
